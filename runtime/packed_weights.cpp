#include "runtime/packed_weights.h"

#include <sys/mman.h>

#include <cstdlib>
#include <vector>

#include "kernels/cpu/panel_gemm.h"
#include "core/error.h"

namespace evla {

void PackedWeights::Free::operator()(float* p) const { std::free(p); }

namespace {

// One weight to pack: its view, the rows it runs against, and where its panels pointer goes.
struct Job {
  const Tensor* w;
  int64_t rows;
  const float** panels;
};

bool pays(const Job& j) {
  if (!j.w->data || j.w->ndim != 2) return false;  // a weight this model does not have
  const int64_t n = j.w->rows(), K = j.w->cols();
  return j.w->row_stride() == K && cpu::panel_packing_pays(j.rows, n, K);
}

}  // namespace

void PackedWeights::pack(ModelWeights& w, const ModelConfig& c, const SafeTensors* source) {
  std::vector<Job> jobs;
  auto add = [&](Linear& l, int64_t rows) { jobs.push_back({&l.w, rows, &l.panels}); };
  const int64_t Np = c.patches_per_camera(), T = c.max_tokens(), K = c.head.horizon, Nh = 1 + K;
  add(w.vision.patch_embed, Np);
  for (auto& b : w.vision.blocks) {
    add(b.qkv, Np);
    add(b.out, Np);
    add(b.fc1, Np);
    add(b.fc2, Np);
  }
  add(w.vision.proj, Np);
  for (auto& l : w.llm.layers) {
    add(l.q, T);
    add(l.k, T);
    add(l.v, T);
    add(l.o, T);
    add(l.gate, T);
    add(l.up, T);
    add(l.down, T);
  }
  HeadWeights& h = w.head;
  for (auto& b : h.blocks) {
    add(b.q, Nh);
    add(b.k, b.cross ? T : Nh);  // cross-attention projects z (T rows) once per control step
    add(b.v, b.cross ? T : Nh);
    add(b.o, Nh);
    add(b.fc1, Nh);
    add(b.fc2, Nh);
  }
  // Not the adaLN / time MLP weights: flow_dit runs them at load only (docs/MODEL.md).
  for (Linear* l : {&h.state_fc1, &h.state_fc2, &h.cond_proj}) add(*l, 1);
  if (c.head.type == HeadType::DdimDit)
    for (Linear* l : {&h.time_fc1, &h.time_fc2}) add(*l, 1);
  for (Linear* l : {&h.act_w1, &h.act_w2, &h.act_w3, &h.dec_fc1, &h.dec_fc2, &h.action_enc, &h.out})
    add(*l, K);

  size_t total = 0;
  std::vector<size_t> offset(jobs.size(), 0);
  for (size_t i = 0; i < jobs.size(); ++i) {
    if (!pays(jobs[i])) continue;
    offset[i] = total;
    // Every panel set starts on a cache line (the kernel's panel loads are aligned).
    total += (static_cast<size_t>(cpu::panel_floats(jobs[i].w->rows(), jobs[i].w->cols())) + 15) /
             16 * 16;
  }
  floats_ = total;
  if (total == 0) return;
  // 2 MiB aligned and sized, and advised into transparent huge pages where the kernel allows
  // it (THP "madvise" mode): one page fault per 2 MiB instead of 512 when the copies are
  // written (fresh 4 KiB pages are costly on VMs), and far fewer TLB misses while a step
  // streams them.
  constexpr size_t kHuge = size_t{2} << 20;
  const size_t bytes = (total * sizeof(float) + kHuge - 1) / kHuge * kHuge;
  float* base = static_cast<float*>(std::aligned_alloc(kHuge, bytes));
#ifdef MADV_HUGEPAGE
  if (base) ::madvise(base, bytes, MADV_HUGEPAGE);  // advice only: 4 KiB pages if refused
#endif
  if (!base)
    throw Error("loading weights: cannot allocate " + std::to_string(total * sizeof(float)) +
                " bytes for the packed weights");
  buf_.reset(base);
  for (size_t i = 0; i < jobs.size(); ++i) {
    if (!pays(jobs[i])) continue;
    const Tensor& t = *jobs[i].w;
    cpu::pack_panels(t.data, t.rows(), t.cols(), base + offset[i]);
    *jobs[i].panels = base + offset[i];
    if (source)
      released_ += source->release_pages(t.data, static_cast<size_t>(t.numel()) * sizeof(float));
  }
}

}  // namespace evla
