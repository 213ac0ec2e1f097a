// Execution hooks: the model runs as an explicit plan of segments (docs/MODEL.md, "Segments and
// hooks"); a hook is called before and after each one. The scheduler is written only against this.
#pragma once
#include <chrono>
#include <cstdint>

#include "core/tensor.h"

namespace evla {

enum class SegmentKind : uint8_t { Vision, LlmLayer, HeadPrepare, HeadStep, HeadKv };
const char* segment_kind_name(SegmentKind k);

struct SegmentId {
  SegmentKind kind;
  int index;  // layer i for LlmLayer, step m for HeadStep, 0 otherwise
};

// Views of a segment's input and output buffers (arena memory, valid for the whole step).
// vision: input empty, output the LLM input [T, Dl]; llm_layer(i): hidden [T, Dl] in and out
// (llm_layer(L-1)'s output is z); head_kv (flow_dit only): input z, no output view (it writes the
// cross-attention K/V of every cross block into the head's buffers, which persist across steps);
// head_prepare: input z, output the state token / condition [1, Dh]; head_step(m): x^m in,
// x^{m+1} out, both [horizon, action_dim].
struct SegmentIO {
  Tensor input;
  Tensor output;
};

class ExecutionHooks {
 public:
  virtual ~ExecutionHooks() = default;
  // Called before a segment. A hook may rewrite `io.input`. Returning true skips the segment: the
  // hook must then have written `io.output` (a skipped head_kv keeps the previous step's
  // cross-attention K/V, which is right only when z is unchanged).
  virtual bool before(const SegmentId& seg, SegmentIO& io) { return false; }
  // Called after a segment (also after a skipped one, with skipped = true).
  virtual void after(const SegmentId& seg, SegmentIO& io, bool skipped) {}
};

// What each segment cost in the last step.
struct SegmentStats {
  SegmentId id{SegmentKind::Vision, 0};
  double flops = 0;    // analytic FLOPs executed (0 when skipped)
  double seconds = 0;  // wall time, hooks excluded
  bool skipped = false;
  std::chrono::steady_clock::time_point start{};  // when it began (skipped: when it was skipped)
};

}  // namespace evla
