// Named-op dispatch for `evla run-op` and its tests: runs one kernel of kernels/kernels.h on named
// input tensors with string attributes and returns named, owned outputs. The op names, tensor
// names and attributes are documented in docs/RUN_OP.md. Every error names the op and the tensor
// or attribute at fault (missing, unknown, or of the wrong shape).
#pragma once
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "core/tensor.h"
#include "core/thread_pool.h"

namespace evla::cpu {

struct OpTensor {
  std::vector<int64_t> shape;
  std::vector<float> data;
};
using OpInputs = std::map<std::string, Tensor>;        // views (e.g. from SafeTensors::get)
using OpAttrs = std::map<std::string, std::string>;     // key=value from the command line
using OpOutputs = std::map<std::string, OpTensor>;

// Runs op `name`. Inputs and attributes the op does not know are errors (typos fail loudly).
OpOutputs run_named_op(const std::string& name, const OpInputs& inputs, const OpAttrs& attrs,
                       ThreadPool& pool);

// All op names, in documentation order.
std::vector<std::string> op_names();

}  // namespace evla::cpu
