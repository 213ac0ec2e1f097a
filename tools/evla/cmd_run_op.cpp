// evla run-op --op NAME --in IN.safetensors --out OUT.safetensors [--attr key=value ...]
//             [--threads N]
// Runs one CPU kernel on named input tensors and writes its named outputs (docs/RUN_OP.md).
#include <chrono>
#include <cstdio>

#include "kernels/cpu/op_registry.h"
#include "kernels/kernels.h"
#include "core/error.h"
#include "runtime/safetensors.h"
#include "tools/evla/command.h"

namespace evla::tool {

namespace {

struct RunOpArgs {
  std::string op, in, out;
  std::vector<std::string> attrs;
  int threads = 1;
  bool list = false;
} args;

int run_run_op() {
  if (args.list) {
    for (const auto& n : cpu::op_names()) std::printf("%s\n", n.c_str());
    return 0;
  }
  if (args.op.empty() || args.out.empty())
    throw Error("run-op: --op and --out are required (see docs/RUN_OP.md; --list names the ops)");
  cpu::OpAttrs attrs;
  for (const auto& kv : args.attrs) {
    const auto eq = kv.find('=');
    if (eq == std::string::npos || eq == 0)
      throw Error("run-op: --attr '" + kv + "' is not of the form key=value");
    const std::string key = kv.substr(0, eq);
    if (attrs.count(key)) throw Error("run-op: attribute '" + key + "' given twice");
    attrs[key] = kv.substr(eq + 1);
  }
  if (args.threads < 1) throw Error("run-op: --threads must be >= 1");
  cpu::init_blas_single_thread();
  ThreadPool pool(args.threads);
  SafeTensors st;
  cpu::OpInputs inputs;
  if (!args.in.empty()) {
    st = SafeTensors::open(args.in);
    for (const auto& n : st.names()) inputs[n] = st.get(n);
  }
  const auto t0 = std::chrono::steady_clock::now();
  cpu::OpOutputs out = cpu::run_named_op(args.op, inputs, attrs, pool);
  const double ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  std::vector<NamedTensor> tensors;
  for (auto& [name, t] : out) {
    std::string shape;
    for (size_t i = 0; i < t.shape.size(); ++i) shape += (i ? "x" : "") + std::to_string(t.shape[i]);
    std::printf("%s: %s [%s]\n", args.op.c_str(), name.c_str(), shape.c_str());
    tensors.push_back(NamedTensor{name, t.shape, std::move(t.data)});
  }
  write_safetensors(args.out, tensors, {{"op", args.op}, {"threads", std::to_string(args.threads)}});
  std::printf("%s: %.3f ms on %d thread(s), wrote %s\n", args.op.c_str(), ms, args.threads,
              args.out.c_str());
  return 0;
}

Registrar reg{"run-op",
              [](CLI::App& app) {
                auto* c = app.add_subcommand(
                    "run-op", "run one CPU kernel on tensors from a .safetensors file (docs/RUN_OP.md)");
                c->add_option("--op", args.op, "op name (see --list)");
                c->add_option("--in", args.in, "input .safetensors with the op's named tensors")
                    ->check(CLI::ExistingFile);
                c->add_option("--out", args.out, "output .safetensors to write");
                c->add_option("--attr", args.attrs, "attribute key=value (repeatable)");
                c->add_option("--threads", args.threads, "threads in the pool (default 1)");
                c->add_flag("--list", args.list, "print the op names and exit");
                return c;
              },
              run_run_op};

}  // namespace
}  // namespace evla::tool
