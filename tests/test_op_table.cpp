// The op table: every op of the run-op registry (kernels/cpu/op_registry.cpp) and every op of
// kernels/vulkan/ops.h is one row, run at several shapes on each backend it has: the CPU kernels
// of kernels/kernels.h, the same through the run-op registry, and the Vulkan device when one is
// present. Every output is judged against a float64 reference by NMSE with the tolerance model
// of tests/op_table.h; every output and input sits between guard regions of sentinels (row gaps
// included), and inputs must come back unchanged. Adding a kernel: one row in table() below.
#include <array>
#include <cstring>
#include <fstream>
#include <memory>
#include <regex>
#include <set>
#include <sstream>

#include "core/error.h"
#include "core/f16.h"
#include "kernels/cpu/panel_gemm.h"
#include "tests/op_table.h"
#include "tests/test_helpers.h"
#if EVLA_HAVE_VULKAN
#include "kernels/vulkan/ops.h"
#include "tests/vulkan_testing.h"
#endif

using namespace evla;
using namespace evla::optable;

namespace {

// ---- guarded storage ---------------------------------------------------------------------------

constexpr uint32_t kSentinel = 0x7FBADBADu;  // a NaN no kernel produces
constexpr int64_t kGuard = 67;               // floats before and after every buffer

uint32_t bits(float f) {
  uint32_t b;
  std::memcpy(&b, &f, 4);
  return b;
}
float sentinel() {
  float f;
  std::memcpy(&f, &kSentinel, 4);
  return f;
}

// A [rows, cols] view with row stride `stride`, kGuard floats into a buffer of span + 2 kGuard.
// Buffers are compared bitwise (the sentinel is a NaN).
struct Layout {
  int64_t rows = 0, cols = 0, stride = 0;
  int64_t span() const { return rows ? (rows - 1) * stride + cols : 0; }
  int64_t size() const { return span() + 2 * kGuard; }
  // The view element at buffer index i, or -1 outside the view.
  int64_t element(int64_t i) const {
    if (i < kGuard || i >= kGuard + span()) return -1;
    const int64_t e = i - kGuard, r = e / stride, c = e % stride;
    return c < cols ? r * cols + c : -1;
  }
  // The buffer image: sentinels everywhere but the view, which holds init ([rows, cols]) or 0.
  std::vector<float> image(const std::vector<float>* init) const {
    std::vector<float> b(static_cast<size_t>(size()), sentinel());
    for (int64_t i = 0; i < size(); ++i)
      if (const int64_t e = element(i); e >= 0) b[i] = init ? (*init)[static_cast<size_t>(e)] : 0.f;
    return b;
  }
  std::vector<float> values(const std::vector<float>& b) const {
    std::vector<float> v(static_cast<size_t>(rows * cols));
    for (int64_t i = 0; i < size(); ++i)
      if (const int64_t e = element(i); e >= 0) v[e] = b[i];
    return v;
  }
  int64_t clobbered(const std::vector<float>& b) const {  // guard floats that changed
    int64_t n = 0;
    for (int64_t i = 0; i < size(); ++i) n += element(i) < 0 && bits(b[i]) != kSentinel;
    return n;
  }
};

int64_t changed(const std::vector<float>& a, const std::vector<float>& b) {
  int64_t n = 0;
  for (size_t i = 0; i < a.size(); ++i) n += bits(a[i]) != bits(b[i]);
  return n;
}

// A host buffer laid out as Layout says.
struct HostBuf {
  Layout l;
  std::vector<float> initial, buf;
  HostBuf(Layout lay, const std::vector<float>* init) : l(lay), initial(l.image(init)), buf(initial) {}
  float* data() { return buf.data() + kGuard; }
  Tensor view() {
    Tensor t(data(), {l.rows, l.cols});
    t.stride[0] = l.stride;
    return t;
  }
};

// A contiguous view of `shape` over p.
Tensor shaped(float* p, const std::vector<int64_t>& shape) {
  Tensor t;
  t.data = p;
  t.ndim = static_cast<int>(shape.size());
  int64_t st = 1;
  for (int i = t.ndim - 1; i >= 0; --i) {
    t.shape[i] = shape[i];
    t.stride[i] = st;
    st *= shape[i];
  }
  return t;
}

}  // namespace

// ---- the backends' environments ------------------------------------------------------------------

// What a row's CPU entry gets: the case, a pool, guarded inputs and outputs.
struct evla::optable::CpuEnv {
  ThreadPool& pool;
  const OpCase& c;
  std::map<std::string, HostBuf> ins, outs;
  std::vector<std::unique_ptr<float[]>> scratch_;

  // A 2-D input [rows, cols]; matrices with their row padding (OpCase::in_pad).
  Tensor in(const std::string& name) {
    const HostTensor& t = c.t(name);
    Layout l{t.rows(), t.cols(), t.cols() + (t.matrix ? c.in_pad(name) : 0)};
    return ins.emplace(name, HostBuf(l, &t.v)).first->second.view();
  }
  // An input's values, contiguous.
  const float* vec(const std::string& name) { return flat(name); }
  const float* opt_vec(const std::string& name) { return c.has(name) ? vec(name) : nullptr; }
  float* flat(const std::string& name) {
    const HostTensor& t = c.t(name);
    Layout l{1, t.numel(), t.numel()};
    return ins.emplace(name + "/flat", HostBuf(l, &t.v)).first->second.data();
  }
  // A 2-D output with the case's row padding, starting as input `init`'s values (or zeros).
  Tensor out(const std::string& name, int64_t rows, int64_t cols, const std::string& init = "") {
    Layout l{rows, cols, cols + c.pad};
    return outs.emplace(name, HostBuf(l, init.empty() ? nullptr : &c.t(init).v)).first->second.view();
  }
  float* flat_out(const std::string& name, int64_t n, const std::string& init = "") {
    Layout l{1, n, n};
    return outs.emplace(name, HostBuf(l, init.empty() ? nullptr : &c.t(init).v)).first->second.data();
  }
  // The view a kernel reads input `in_name` from and the output it writes: one buffer when the
  // case is in place.
  std::pair<Tensor, Tensor> in_out(const std::string& in_name, const std::string& out_name) {
    const HostTensor& t = c.t(in_name);
    Tensor y = out(out_name, t.rows(), t.cols(), c.in_place ? in_name : "");
    return {c.in_place ? y : in(in_name), y};
  }
  float* scratch(int64_t n) {  // 64-byte aligned
    scratch_.emplace_back(new float[static_cast<size_t>(n) + 16]);
    const uintptr_t p = reinterpret_cast<uintptr_t>(scratch_.back().get());
    return reinterpret_cast<float*>((p + 63) & ~uintptr_t{63});
  }
};

#if EVLA_HAVE_VULKAN
namespace {
struct VkBuf {
  Layout l;
  vk::Buffer whole;
  std::vector<float> initial;
  vk::Mat view() const {
    return vk::Mat(whole.sub_floats(kGuard, static_cast<uint64_t>(l.span())), uint32_t(l.rows),
                   uint32_t(l.cols), uint32_t(l.stride));
  }
};
}  // namespace

// What a row's Vulkan entry gets: the context, the command buffer being recorded, guarded inputs
// and outputs in device memory.
struct evla::optable::VkEnv {
  vk::Context& ctx;
  vk::Cmd& cmd;
  const OpCase& c;
  std::map<std::string, VkBuf> ins, outs;
  std::map<std::string, int64_t> compared;  // outputs with room past the values compared

  VkBuf& upload(std::map<std::string, VkBuf>& m, const std::string& key, Layout l,
                const std::vector<float>* init) {
    auto it = m.find(key);
    if (it != m.end()) return it->second;
    VkBuf b{l, ctx.alloc_floats(static_cast<uint64_t>(l.size())), l.image(init)};
    ctx.upload(b.whole, b.initial.data(), b.initial.size() * 4);
    return m.emplace(key, std::move(b)).first->second;
  }
  vk::Mat in(const std::string& name) {
    const HostTensor& t = c.t(name);
    return upload(ins, name, Layout{t.rows(), t.cols(), t.cols() + (t.matrix ? c.in_pad(name) : 0)}, &t.v).view();
  }
  // A weight matrix stored as F16; with row padding a view 2 rows into a larger matrix (an
  // offset in F16 elements, as for a part of a fused weight; sub-buffers start on whole words).
  vk::Mat in_f16(const std::string& name) {
    const HostTensor& t = c.t(name);
    const uint32_t skip = c.pad ? 2 : 0, rows = uint32_t(t.rows()), cols = uint32_t(t.cols());
    std::vector<float> all(size_t(rows + skip) * cols, 1000.f);
    std::copy(t.v.begin(), t.v.end(), all.begin() + size_t(skip) * cols);
    return vk::upload_f16(ctx, all.data(), rows + skip, cols).row_slice(skip, rows);
  }
  vk::Buffer vec(const std::string& name) {
    const HostTensor& t = c.t(name);
    return upload(ins, name + "/flat", Layout{1, t.numel(), t.numel()}, &t.v).view().buf;
  }
  vk::Buffer opt_vec(const std::string& name) { return c.has(name) ? vec(name) : vk::Buffer{}; }
  // An image input [H, W, 3] as bytes (the buffer rounded up to whole words).
  vk::Buffer bytes(const std::string& name) {
    const HostTensor& t = c.t(name);
    std::vector<uint8_t> b((t.v.size() + 3) / 4 * 4, 0);
    for (size_t i = 0; i < t.v.size(); ++i) b[i] = static_cast<uint8_t>(t.v[i]);
    vk::Buffer buf = ctx.alloc(b.size());
    ctx.upload(buf, b.data(), b.size());
    return buf;
  }
  vk::Buffer scratch(uint64_t floats) { return ctx.alloc_floats(std::max<uint64_t>(floats, 1)); }
  vk::Mat out(const std::string& name, int64_t rows, int64_t cols, const std::string& init = "") {
    return upload(outs, name, Layout{rows, cols, cols + c.pad}, init.empty() ? nullptr : &c.t(init).v).view();
  }
  // A contiguous output of n values; `room` floats of it are the kernel's (n when 0).
  vk::Buffer flat_out(const std::string& name, int64_t n, const std::string& init = "", int64_t room = 0) {
    room = std::max(room, n);
    std::vector<float> start(static_cast<size_t>(room), 0.f);
    if (!init.empty()) std::copy(c.t(init).v.begin(), c.t(init).v.end(), start.begin());
    compared[name] = n;
    return upload(outs, name, Layout{1, room, room}, &start).view().buf;
  }
  std::pair<vk::Mat, vk::Mat> in_out(const std::string& in_name, const std::string& out_name) {
    const HostTensor& t = c.t(in_name);
    vk::Mat y = out(out_name, t.rows(), t.cols(), c.in_place ? in_name : "");
    return {c.in_place ? y : in(in_name), y};
  }
};
#endif

// ---- judging -------------------------------------------------------------------------------------

namespace {

struct Verdict {
  std::vector<std::string> problems;  // guards, inputs, shapes, validation, exceptions
  std::vector<std::string> accuracy;  // outputs past their tolerance
  double worst_nmse = 0, worst_ratio = 0;  // over the case's outputs; ratio = NMSE / tolerance
  bool passed() const { return problems.empty() && accuracy.empty(); }
};

std::string where(const OpRow& row, const OpCase& c, const std::string& backend) {
  return row.name() + " [" + c.label + "] on " + backend;
}

std::string sci(double v) {
  std::ostringstream s;
  s.precision(2);
  s << std::scientific << v;
  return s.str();
}

void judge(const OpRow& row, const OpCase& c, const std::string& backend,
           const std::map<std::string, std::vector<float>>& got, Verdict& v) {
  const double tol = c.tolerance();
  for (const auto& [name, want] : c.ref) {
    auto it = got.find(name);
    if (it == got.end()) {
      v.problems.push_back(where(row, c, backend) + ": no output '" + name + "'");
      continue;
    }
    const double e = nmse(it->second, want.v);
    v.worst_nmse = std::max(v.worst_nmse, e);
    v.worst_ratio = std::max(v.worst_ratio, tol > 0 ? e / tol : (e > 0 ? INFINITY : 0.0));
    if (!(e <= tol))
      v.accuracy.push_back(where(row, c, backend) + ": output '" + name + "' NMSE " + sci(e) +
                           " > tolerance " + sci(tol));
  }
}

void check_inputs(const OpRow& row, const OpCase& c, const std::string& backend, CpuEnv& e, Verdict& v) {
  for (auto& [name, b] : e.ins)
    if (const int64_t n = changed(b.initial, b.buf))
      v.problems.push_back(where(row, c, backend) + ": input '" + name + "' changed (" +
                           std::to_string(n) + " floats)");
}

Verdict run_cpu(const OpRow& row, const OpCase& c, ThreadPool& pool, const std::string& backend = "cpu") {
  Verdict v;
  CpuEnv e{pool, c, {}, {}, {}};
  row.cpu(e);
  std::map<std::string, std::vector<float>> got;
  for (auto& [name, b] : e.outs) {
    if (const int64_t n = b.l.clobbered(b.buf))
      v.problems.push_back(where(row, c, backend) + ": " + std::to_string(n) +
                           " guard floats around output '" + name + "' changed");
    got[name] = b.l.values(b.buf);
  }
  check_inputs(row, c, backend, e, v);
  judge(row, c, backend, got, v);
  return v;
}

// The same op through cpu::run_named_op, from the case's named inputs and attributes.
Verdict run_registry(const OpRow& row, const OpCase& c, ThreadPool& pool) {
  const std::string backend = "run-op registry";
  Verdict v;
  CpuEnv e{pool, c, {}, {}, {}};
  cpu::OpInputs inputs;
  for (const auto& [name, t] : c.in) inputs[name] = t.matrix ? e.in(name) : shaped(e.flat(name), t.shape);
  const cpu::OpOutputs out = cpu::run_named_op(row.op, inputs, c.attrs, pool);
  std::map<std::string, std::vector<float>> got;
  for (const auto& [name, want] : c.ref) {
    auto it = out.find(name);
    if (it == out.end()) continue;  // judge reports it
    if (it->second.shape != want.shape)
      v.problems.push_back(where(row, c, backend) + ": output '" + name + "' has the wrong shape");
    got[name] = it->second.data;
  }
  check_inputs(row, c, backend, e, v);
  judge(row, c, backend, got, v);
  return v;
}

#if EVLA_HAVE_VULKAN
Verdict run_vk(const OpRow& row, const OpCase& c, vk::Context& ctx, const std::string& backend) {
  Verdict v;
  const uint64_t mark = ctx.pool().mark();
  const uint64_t messages = ctx.validation_message_count();
  struct Release {  // pool space back even when recording throws
    vk::Context& ctx;
    uint64_t mark;
    ~Release() {
      ctx.wait();
      ctx.pool().reset(mark);
    }
  } release{ctx, mark};
  auto cmd = ctx.new_cmd();
  cmd->begin();
  VkEnv e{ctx, *cmd, c, {}, {}, {}};
  row.vk(e);
  cmd->end();
  ctx.run(*cmd);
  std::map<std::string, std::vector<float>> got;
  auto download = [&](const VkBuf& b) {
    std::vector<float> h(static_cast<size_t>(b.l.size()));
    ctx.download(b.whole, h.data(), h.size() * 4);
    return h;
  };
  for (auto& [name, b] : e.outs) {
    const auto h = download(b);
    if (const int64_t n = b.l.clobbered(h))
      v.problems.push_back(where(row, c, backend) + ": " + std::to_string(n) +
                           " guard floats around output '" + name + "' changed");
    auto vals = b.l.values(h);
    if (e.compared.count(name)) vals.resize(static_cast<size_t>(e.compared[name]));
    got[name] = std::move(vals);
  }
  for (auto& [name, b] : e.ins)
    if (const int64_t n = changed(b.initial, download(b)))
      v.problems.push_back(where(row, c, backend) + ": input '" + name + "' changed (" +
                           std::to_string(n) + " floats)");
  const auto msgs = ctx.validation_messages();
  for (size_t i = messages; i < msgs.size(); ++i)
    v.problems.push_back(where(row, c, backend) + ": Vulkan validation: " + msgs[i]);
  judge(row, c, backend, got, v);
  return v;
}
#endif

// ---- cases ---------------------------------------------------------------------------------------

ktest::Rng rng_for(uint64_t seed) { return ktest::Rng(seed * 7919 + 17); }

// A weight (always contiguous: kernels.h takes W [N, K] contiguous).
HostTensor weight(ktest::Rng& g, int64_t n, int64_t k, float sd) { return randn(g, {n, k}, sd, 0.f, false); }

cpu::Epilogue epilogue(const OpCase& c) {
  const std::string e = c.str("epilogue", "none");
  return e == "gelu" ? cpu::Epilogue::Gelu : e == "silu" ? cpu::Epilogue::Silu : cpu::Epilogue::None;
}
std::string fmt(double v) {
  std::ostringstream s;
  s << v;
  return s.str();
}

// linear: 1-row (sgemv / one-row sgemm), few-row, many-row and skinny (17 x 1536 x 1536) shapes,
// K below the SIMD width; bias, GELU/SiLU epilogues, residual accumulate, padded x and y.
// f16_weights: weights rounded to F16 values (the F16-weights row stores them exactly).
std::vector<OpCase> linear_cases(uint64_t seed, bool packed_shapes, bool f16_weights = false) {
  struct S { int64_t M, N, K; };
  const std::vector<S> shapes =
      packed_shapes
          ? std::vector<S>{{1, 130, 65}, {7, 64, 33}, {17, 200, 129}, {96, 70, 40}, {100, 130, 65}, {17, 520, 520}}
          : std::vector<S>{{1, 1, 1},     {1, 7, 16},    {1, 700, 600},  {3, 130, 257},  {7, 33, 80},
                           {17, 384, 128}, {33, 65, 65}, {33, 200, 7},   {64, 1, 1},     {257, 96, 193},
                           {17, 1536, 1536}};
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (const S& s : shapes)
    for (int rep = 0; rep < (s.N * s.K > 1000000 ? 1 : 2); ++rep, ++i) {
      OpCase c;
      // 0 bias, 1 gelu, 2 silu + bias, 3 bias + accumulate, 4 accumulate, 5 neither (an
      // activation with accumulate is rejected by both backends)
      const int kind = i % 6;
      const std::string ep = kind == 1 ? "gelu" : kind == 2 ? "silu" : "none";
      const bool bias = kind == 0 || kind == 2 || kind == 3, acc = kind == 3 || kind == 4;
      c.pad = (i % 2) * 3;
      c.in["x"] = randn(g, {s.M, s.K});
      c.in["w"] = weight(g, s.N, s.K, 1.f / std::sqrt(float(s.K)));
      if (f16_weights)
        for (float& v : c.in["w"].v) v = f16_to_f32(f32_to_f16(v));
      if (bias) c.in["b"] = randv(g, s.N);
      if (acc) c.in["y"] = randn(g, {s.M, s.N});
      if (ep != "none") c.attrs["epilogue"] = ep;
      if (acc) c.attrs["accumulate"] = "1";
      auto ref = matmul(c.t("x").d(), c.t("w").d(), nullptr, s.M, s.K, s.N);
      for (size_t j = 0; j < ref.size(); ++j) {
        double r = ref[j] + (bias ? c.t("b").v[j % s.N] : 0.f);
        ref[j] = apply_epilogue(r, epilogue(c)) + (acc ? c.t("y").v[j] : 0.f);
      }
      c.ref["out"] = expect({s.M, s.N}, std::move(ref));
      c.terms = double(s.K) + (ep == "none" ? 2 : 8);
      c.label = "M " + std::to_string(s.M) + " N " + std::to_string(s.N) + " K " + std::to_string(s.K) +
                " " + ep + (bias ? " bias" : "") + (acc ? " accumulate" : "") + " pad " + std::to_string(c.pad);
      out.push_back(std::move(c));
    }
  return out;
}

// linear with explicit matmul tilings (the default's two, and an odd one).
std::vector<OpCase> linear_tiles_cases() {
  std::vector<OpCase> cs = linear_cases(104, false);
  for (size_t i = 0; i < cs.size(); ++i) {
    cs[i].attrs["tiles"] = std::to_string(i % 3);
    cs[i].label += " tiles " + std::to_string(i % 3);
    cs[i].cpu = false;
  }
  return cs;
}

// linear with F16 weights: weights that F16 represents, so the reference is exact and the F32
// bound checks F32 arithmetic on them (F16 storage only).
std::vector<OpCase> linear_f16_cases() {
  std::vector<OpCase> cs = linear_cases(102, false, true);
  for (auto& c : cs) c.cpu = false;
  return cs;
}

struct AttnCase {
  int Tq, Tk, heads, kv, hd;
  bool causal, fused;
  float scale;
  float qk_sd = 1.5f;  // logits of size ~qk_sd^2 (cond)
};
cpu::AttentionShape attention_shape(const OpCase& c) {
  cpu::AttentionShape s;
  s.heads = c.integer("heads");
  s.kv_heads = c.integer("kv_heads", s.heads);
  s.causal = c.flag("causal");
  s.scale = static_cast<float>(c.num("scale", 0));
  s.head_dim = c.has("qkv") ? int(c.t("qkv").cols() / (s.heads + 2 * s.kv_heads)) : int(c.t("q").cols() / s.heads);
  return s;
}
// Self (fused qkv views) and cross attention, GQA, causal with Tq != Tk (rows without keys),
// head dims 8..256 incl. 20 (generic path) and 8, 24, 40, 56, 72, 104 (each cut of the AVX-512
// masked tail), the lanes path (>= 128 rows), past the few-query kernel's key bound (1100 keys),
// an explicit scale and logits of order 30 (the online max). cond: the logits' size (an F32
// score s carries an error ~u |s|, which the softmax passes on).
std::vector<OpCase> attention_cases(uint64_t seed, int max_hd) {
  const AttnCase all[] = {
      {1, 1, 2, 1, 32, false, false, 0},    {7, 7, 4, 2, 64, true, true, 0},
      {33, 33, 4, 4, 80, true, true, 0},    {33, 33, 4, 1, 72, false, false, 0},
      {257, 257, 2, 1, 32, true, true, 0},  {130, 130, 2, 2, 20, false, false, 0},
      {17, 257, 4, 2, 64, false, false, 0}, {7, 33, 2, 1, 128, true, false, 0},
      {33, 7, 2, 2, 64, true, false, 0},    {17, 17, 2, 2, 256, false, false, 0},
      {17, 1100, 2, 1, 32, false, false, 0}, {9, 9, 3, 3, 16, false, true, 0.5f},
      {1, 33, 4, 4, 64, true, false, 0},    {7, 7, 2, 2, 8, true, false, 0},
      {33, 33, 4, 2, 24, false, true, 0},   {1, 1, 2, 1, 40, false, false, 0},
      {257, 257, 2, 2, 56, true, false, 0}, {17, 256, 4, 4, 104, false, false, 0},
      {33, 100, 4, 2, 32, false, false, 0, 3.f}, {70, 70, 2, 1, 64, true, true, 0, 3.f}};
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (const AttnCase& a : all) {
    if (a.hd > max_hd) continue;
    OpCase c;
    c.pad = (i++ % 2) * 5;
    const int64_t qw = int64_t{a.heads} * a.hd, kw = int64_t{a.kv} * a.hd;
    HostTensor q = randn(g, {a.Tq, qw}, a.qk_sd), k = randn(g, {a.Tk, kw}, a.qk_sd), v = randn(g, {a.Tk, kw});
    if (a.fused) {
      HostTensor f{{a.Tq, qw + 2 * kw}, std::vector<float>(size_t(a.Tq * (qw + 2 * kw))), true};
      for (int64_t r = 0; r < a.Tq; ++r) {
        std::copy_n(&q.v[r * qw], qw, &f.v[r * (qw + 2 * kw)]);
        std::copy_n(&k.v[r * kw], kw, &f.v[r * (qw + 2 * kw) + qw]);
        std::copy_n(&v.v[r * kw], kw, &f.v[r * (qw + 2 * kw) + qw + kw]);
      }
      c.in["qkv"] = std::move(f);
    } else {
      c.in["q"] = q;
      c.in["k"] = k;
      c.in["v"] = v;
    }
    c.attrs["heads"] = std::to_string(a.heads);
    c.attrs["kv_heads"] = std::to_string(a.kv);
    if (a.causal) c.attrs["causal"] = "1";
    if (a.scale != 0) c.attrs["scale"] = fmt(a.scale);
    const cpu::AttentionShape s = attention_shape(c);
    c.ref["out"] = expect({a.Tq, qw}, attention_ref(q.d(), k.d(), v.d(), a.Tq, a.Tk, s));
    c.terms = a.hd + a.Tk + 8;
    c.cond = std::max(1.f, a.qk_sd * a.qk_sd);
    c.label = "Tq " + std::to_string(a.Tq) + " Tk " + std::to_string(a.Tk) + " heads " +
              std::to_string(a.heads) + "/" + std::to_string(a.kv) + " hd " + std::to_string(a.hd) +
              (a.causal ? " causal" : "") + (a.fused ? " fused qkv" : "") +
              (a.scale != 0 ? " scale " + fmt(a.scale) : "") + " qk sd " + fmt(a.qk_sd) + " pad " +
              std::to_string(c.pad);
    out.push_back(std::move(c));
  }
  return out;
}

// Row norms: 1-column and 1-row shapes, widths off the SIMD width, rows with a large mean
// (cond: the centring), in place and out of place, LayerNorm with each affine subset.
std::vector<OpCase> norm_cases(uint64_t seed, Norm kind) {
  const int64_t shapes[][2] = {{1, 1},     {3, 1},   {1, 32},   {2, 17},   {33, 7},
                               {7, 80},    {33, 192}, {257, 128}, {5, 1000}, {2, 4099}};
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes) {
    const int64_t R = sh[0], C = sh[1];
    OpCase c;
    const float mean = (i % 3 == 2) ? 50.f : 0.f, sd = 2.f;
    c.pad = (i % 2) * 3;
    c.in_place = i % 4 == 1;
    c.in["x"] = randn(g, {R, C}, sd, mean);
    const float eps = i % 5 == 4 ? 1e-5f : 1e-6f;
    c.attrs["eps"] = fmt(eps);
    const std::vector<double> x = c.t("x").d();
    std::string what;
    if (kind == Norm::Rms) {
      c.in["w"] = randv(g, C);
      const auto w = c.t("w").d();
      c.ref["out"] = expect({R, C}, norm_ref(kind, x, R, C, &w, nullptr, eps));
    } else if (kind == Norm::Layer) {
      const int affine = i % 4;  // 0 none, 1 w, 2 b, 3 both
      if (affine & 1) c.in["w"] = randv(g, C);
      if (affine & 2) c.in["b"] = randv(g, C);
      std::vector<double> w = c.has("w") ? c.t("w").d() : std::vector<double>{};
      std::vector<double> b = c.has("b") ? c.t("b").d() : std::vector<double>{};
      c.ref["out"] =
          expect({R, C}, norm_ref(kind, x, R, C, c.has("w") ? &w : nullptr, c.has("b") ? &b : nullptr, eps));
      what = affine == 0 ? " no affine" : affine == 1 ? " w" : affine == 2 ? " b" : " w b";
    } else {
      c.in["shift"] = randv(g, C);
      c.in["scale"] = randv(g, C, 0.5f);
      const auto sh1 = c.t("shift").d(), sc = c.t("scale").d();
      c.ref["out"] = expect({R, C}, norm_ref(kind, x, R, C, &sh1, &sc, eps));
    }
    c.terms = double(C) + 8;
    c.cond = kind == Norm::Rms ? 1.0 : (std::fabs(mean) + sd) / sd;
    c.label = "R " + std::to_string(R) + " C " + std::to_string(C) + " mean " + fmt(mean) + what +
              " eps " + fmt(eps) + (c.in_place ? " in place" : "") + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
    ++i;
  }
  return out;
}

// RoPE: head dims 2..80 (18: a half not a multiple of the SIMD width; 16: a half of 8 floats),
// pos0 up to 1000, two thetas. cond: the largest angle (an F32 angle of size a carries an error
// of ~u a).
std::vector<OpCase> rope_cases() {
  struct S { int64_t T; int heads, hd, pos0; double theta; };
  const S all[] = {{1, 2, 32, 0, 1e4}, {7, 4, 64, 3, 1e4}, {33, 6, 32, 0, 1e4}, {257, 2, 80, 0, 1e4},
                   {17, 1, 64, 200, 1e4}, {5, 3, 18, 1000, 5e5}, {2, 1, 2, 7, 1e4}, {9, 2, 16, 3, 1e4}};
  ktest::Rng g = rng_for(4);
  std::vector<OpCase> out;
  int i = 0;
  for (const S& s : all) {
    OpCase c;
    c.pad = (i++ % 2) * 6;
    c.in["x"] = randn(g, {s.T, int64_t{s.heads} * s.hd});
    c.attrs["heads"] = std::to_string(s.heads);
    c.attrs["theta"] = fmt(s.theta);
    if (s.pos0) c.attrs["pos0"] = std::to_string(s.pos0);
    c.ref["out"] =
        expect({s.T, int64_t{s.heads} * s.hd}, rope_ref(c.t("x").d(), s.T, s.heads, s.hd, s.theta, s.pos0));
    c.terms = 4;
    c.cond = std::max<double>(1, s.pos0 + s.T - 1);
    c.label = "T " + std::to_string(s.T) + " heads " + std::to_string(s.heads) + " hd " + std::to_string(s.hd) +
              " pos0 " + std::to_string(s.pos0) + " theta " + fmt(s.theta) + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
  }
  return out;
}

// Elementwise shapes: a single value, odd 2-D shapes, a long row, a 3-D tensor (the registry
// takes any shape). `matrix`: 2-D operands with row padding (the Vulkan 2-D forms).
const std::vector<std::vector<int64_t>>& eltwise_shapes() {
  static const std::vector<std::vector<int64_t>> s = {{1, 1}, {7, 33}, {257, 65}, {1, 70001}, {3, 5, 17}};
  return s;
}
std::string shape_label(const std::vector<int64_t>& s) {
  std::string l;
  for (int64_t d : s) l += (l.empty() ? "" : "x") + std::to_string(d);
  return l;
}

// One input x -> out = f(x) (activations); the 7x33 case starts with the extremes of the
// exp/tanh ranges.
std::vector<OpCase> activation_cases(uint64_t seed, double (*f)(double)) {
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (const auto& shape : eltwise_shapes()) {
    OpCase c;
    c.pad = (i % 2) * 2;
    HostTensor x = randn(g, shape, 3.f, 0.f, shape.size() == 2);
    if (i == 1) {
      const float ext[] = {-100.f, -88.f, -30.f, -10.f, -1e-20f, 0.f, 1e-20f, 10.f, 30.f, 88.f, 100.f};
      std::copy(std::begin(ext), std::end(ext), x.v.begin());
    }
    c.in["x"] = x;
    c.ref["out"] = expect(shape, apply_each(x.d(), f));
    c.terms = 8;
    c.label = shape_label(shape) + (i == 1 ? " with extremes" : "") + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
    ++i;
  }
  // The negative tail alone, where the outputs are small: an accurate kernel keeps them to a few
  // ulps relative (a formula that cancels, 1 + tanh(u) -> 0, does not).
  OpCase c;
  HostTensor x{{3, 67}, std::vector<float>(201), true};
  for (size_t j = 0; j < x.v.size(); ++j) x.v[j] = -2.f - 4.f * float(j) / 200.f;
  c.in["x"] = x;
  c.ref["out"] = expect(x.shape, apply_each(x.d(), f));
  c.terms = 8;
  c.pad = 1;
  c.label = "negative tail x in [-6, -2] 3x67 pad 1";
  out.push_back(std::move(c));
  // The whole range [-20, 20] in steps of 0.005.
  OpCase sweep;
  HostTensor xs{{3, 2667}, std::vector<float>(8001), true};
  for (size_t j = 0; j < xs.v.size(); ++j) xs.v[j] = -20.f + 0.005f * float(j);
  sweep.in["x"] = xs;
  sweep.ref["out"] = expect(xs.shape, apply_each(xs.d(), f));
  sweep.terms = 8;
  sweep.pad = 2;
  sweep.label = "sweep x in [-20, 20] step 0.005 3x2667 pad 2";
  out.push_back(std::move(sweep));
  return out;
}

// Two same-shape operands (a/b, x/y, x/v, x/eps as the registry names them) and gated_residual's
// [cols] gate; `op` picks the element formula.
enum class Elt { Add, Mul, SiluMul, Axpy, Gated, Euler, Ddim };
std::vector<OpCase> binary_cases(uint64_t seed, Elt op, bool matrix) {
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (const auto& shape : eltwise_shapes()) {
    if ((matrix || op == Elt::Gated) && shape.size() != 2) continue;
    OpCase c;
    c.pad = (i % 2) * 3;
    c.in_place = i % 3 == 1;
    const char* an = op == Elt::Gated || op == Elt::Euler || op == Elt::Ddim ? "x" : "a";
    const char* bn = op == Elt::Gated ? "y" : op == Elt::Euler ? "v" : op == Elt::Ddim ? "eps" : "b";
    const bool bmat = matrix || op == Elt::Gated;
    // The first operand is a 2-D view for the registry too (it copies strided inputs); the
    // second is a contiguous vector except for the 2-D forms and gated_residual's y.
    HostTensor a = randn(g, shape, op == Elt::Ddim ? 3.f : 1.f, 0.f, shape.size() == 2);
    HostTensor b = randn(g, shape, 1.f, 0.f, bmat);
    const int64_t C = a.cols();
    std::vector<float> gate = op == Elt::Gated ? g.normals(size_t(C)) : std::vector<float>{};
    // Scalars as the kernels get them (F32).
    const double s = 2.5, dt = float(i % 2 ? -0.1 : 0.25);
    const double ab = float(i % 2 ? 0.3 : 0.01), abp = float(i % 2 ? 0.8 : 1.0), clip = i % 3 == 2 ? 1.0 : 0.0;
    std::vector<double> ref(a.v.size());
    for (size_t j = 0; j < ref.size(); ++j) {
      const double x = a.v[j], y = b.v[j];
      switch (op) {
        case Elt::Add: ref[j] = x + y; break;
        case Elt::Mul: ref[j] = x * y; break;
        case Elt::SiluMul: ref[j] = silu_ref(x) * y; break;
        case Elt::Axpy: ref[j] = x + s * y; break;
        case Elt::Gated: ref[j] = x + gate[j % C] * y; break;
        case Elt::Euler: ref[j] = x + dt * y; break;
        case Elt::Ddim: {
          double x0 = (x - std::sqrt(1 - ab) * y) / std::sqrt(ab);
          if (clip > 0) x0 = std::clamp(x0, -clip, clip);
          ref[j] = std::sqrt(abp) * x0 + std::sqrt(1 - abp) * y;
        }
      }
    }
    c.in[an] = a;
    c.in[bn] = b;
    std::string what;
    if (op == Elt::Gated) c.in["gate"] = HostTensor{{C}, gate, false};
    if (op == Elt::Axpy) c.attrs["s"] = fmt(s);
    if (op == Elt::Euler) {
      c.attrs["dt"] = fmt(dt);
      what = " dt " + fmt(dt);
    }
    if (op == Elt::Ddim) {
      c.attrs["alpha_bar"] = fmt(ab);
      c.attrs["alpha_bar_prev"] = fmt(abp);
      if (clip > 0) c.attrs["clip"] = fmt(clip);
      what = " alpha_bar " + fmt(ab) + " prev " + fmt(abp) + " clip " + fmt(clip);
    }
    c.ref["out"] = expect(shape, std::move(ref));
    // Roundings: add/mul 1; axpy, gated, euler 2; the DDIM update ~6 (its two sums do not
    // cancel on these inputs: cond 1); silu * b as an activation.
    c.terms = op == Elt::Add || op == Elt::Mul ? 1 : op == Elt::SiluMul ? 9 : op == Elt::Ddim ? 6 : 2;
    c.label = shape_label(shape) + what + (c.in_place ? " in place" : "") + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
    ++i;
  }
  return out;
}

// The MLPs: 1-row to 257-row, widths off the SIMD width, with and without accumulate (and the
// GELU MLP's optional biases).
std::vector<OpCase> mlp_cases(uint64_t seed, bool swiglu) {
  const int64_t shapes[][3] = {{1, 32, 64}, {7, 33, 70}, {17, 128, 512}, {33, 80, 96}, {257, 64, 160}};
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes) {
    const int64_t M = sh[0], D = sh[1], F = sh[2];
    OpCase c;
    c.pad = (i % 2) * 4;
    const bool acc = i % 2 == 0, bias = i % 3 != 1;
    c.in["x"] = randn(g, {M, D});
    const std::vector<double> x = c.t("x").d();
    std::vector<double> h;
    if (swiglu) {
      c.in["w_gate"] = weight(g, F, D, 1.f / std::sqrt(float(D)));
      c.in["w_up"] = weight(g, F, D, 1.f / std::sqrt(float(D)));
      c.in["w_down"] = weight(g, D, F, 1.f / std::sqrt(float(F)));
      h = matmul(x, c.t("w_gate").d(), nullptr, M, D, F);
      const auto u = matmul(x, c.t("w_up").d(), nullptr, M, D, F);
      for (size_t j = 0; j < h.size(); ++j) h[j] = silu_ref(h[j]) * u[j];
    } else {
      c.in["w1"] = weight(g, F, D, 1.f / std::sqrt(float(D)));
      c.in["w2"] = weight(g, D, F, 1.f / std::sqrt(float(F)));
      if (bias) {
        c.in["b1"] = randv(g, F);
        c.in["b2"] = randv(g, D);
      }
      std::vector<double> b1 = bias ? c.t("b1").d() : std::vector<double>{};
      h = apply_each(matmul(x, c.t("w1").d(), bias ? &b1 : nullptr, M, D, F), gelu_ref);
    }
    std::vector<double> b2 = !swiglu && bias ? c.t("b2").d() : std::vector<double>{};
    auto y = matmul(h, c.t(swiglu ? "w_down" : "w2").d(), b2.empty() ? nullptr : &b2, M, F, D);
    if (acc) {
      c.in["y"] = randn(g, {M, D});
      c.attrs["accumulate"] = "1";
      for (size_t j = 0; j < y.size(); ++j) y[j] += c.t("y").v[j];
    }
    c.ref["out"] = expect({M, D}, std::move(y));
    c.terms = double(D + F) + 16;
    c.label = "M " + std::to_string(M) + " D " + std::to_string(D) + " F " + std::to_string(F) +
              (!swiglu && bias ? " biases" : "") + (acc ? " accumulate" : "") + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
    ++i;
  }
  return out;
}

std::vector<OpCase> patch_embed_cases() {
  const int shapes[][4] = {{8, 8, 8, 16},    {24, 40, 8, 33},   {28, 14, 7, 7}, {7, 14, 7, 5},
                           {32, 48, 16, 40}, {64, 64, 8, 128}, {24, 40, 4, 33}};
  ktest::Rng g = rng_for(13);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& s : shapes) {
    const int H = s[0], W = s[1], P = s[2];
    const int64_t D = s[3], np = int64_t{H / P} * (W / P), L = int64_t{P} * P * 3;
    OpCase c;
    c.pad = (i % 2) * 3;
    HostTensor img{{H, W, 3}, std::vector<float>(size_t(H) * W * 3), false};
    for (auto& p : img.v) p = static_cast<float>(g.pick(0, 255));
    c.in["image"] = img;
    c.in["w"] = weight(g, D, L, 0.05f);
    if (i % 3 != 2) c.in["b"] = randv(g, D);
    c.in["pos"] = randn(g, {np, D});
    c.attrs["patch"] = std::to_string(P);
    std::vector<double> b = c.has("b") ? c.t("b").d() : std::vector<double>{};
    auto ref = matmul(patches_ref(img.d(), H, W, P), c.t("w").d(), c.has("b") ? &b : nullptr, np, L, D);
    for (size_t j = 0; j < ref.size(); ++j) ref[j] += c.t("pos").v[j];
    c.ref["out"] = expect({np, D}, std::move(ref));
    c.terms = double(L) + 4;
    c.label = std::to_string(H) + "x" + std::to_string(W) + " patch " + std::to_string(P) + " D " +
              std::to_string(D) + (c.has("b") ? " bias" : "") + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
    ++i;
  }
  return out;
}

// cond: t, the largest angle.
std::vector<OpCase> timestep_cases() {
  const std::pair<int, float> all[] = {{2, 0.f},     {8, 1.f},   {128, 250.5f}, {130, 999.f},
                                       {256, 999.f}, {256, 3.f}, {6, 42.f}};
  std::vector<OpCase> out;
  for (auto [dim, t] : all) {
    OpCase c;
    c.attrs["t"] = fmt(t);
    c.attrs["dim"] = std::to_string(dim);
    c.ref["out"] = expect({dim}, timestep_ref(t, dim));
    c.terms = 4;
    c.cond = std::max(1.f, t);
    c.label = "dim " + std::to_string(dim) + " t " + fmt(t);
    out.push_back(std::move(c));
  }
  return out;
}

// CKA family. x [T, D] and y = 0.7 x + noise + 3 (CKA away from 0 and 1; the +3 makes the
// centring matter: cond). Gram form (T < D), feature form (T >= D), a single token, and a
// constant x (its Gram is zero: CKA 0, not 0/0; 0.75 with T = 8 centres to exact zeros).
enum class Cka { Linear, Gram, Anchor };
std::vector<OpCase> cka_cases(uint64_t seed, Cka which) {
  // {100, 512}, {300, 256}: Grams large enough to split over the pool; {8, 16}: constant x.
  const int64_t shapes[][2] = {{7, 64}, {33, 192}, {80, 32}, {257, 32}, {2, 5},     {64, 64},
                               {100, 7}, {1, 8},   {100, 512}, {300, 256}, {8, 16}};
  ktest::Rng g = rng_for(seed);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes) {
    const int64_t T = sh[0], D = sh[1];
    const bool constant = T == 8 && D == 16;
    OpCase c;
    c.pad = (i++ % 2) * 3;
    HostTensor x = randn(g, {T, D}), y = randn(g, {T, D}, 1.f, 3.f);
    for (size_t j = 0; j < y.v.size(); ++j) y.v[j] += 0.7f * x.v[j];
    if (constant) {
      std::fill(x.v.begin(), x.v.end(), 0.75f);
      if (which == Cka::Gram) y = x;
    }
    const auto kx = gram_ref(x.d(), T, D), ky = gram_ref(y.d(), T, D);
    if (which == Cka::Linear) {
      c.in["x"] = x;
      c.in["y"] = y;
      c.ref["cka"] = expect({1}, {cka_ref(kx, ky)});
    } else if (which == Cka::Gram) {
      c.in["x"] = y;
      c.ref["gram"] = expect({T, T}, ky);
      c.ref["norm"] = expect({1}, {std::sqrt(frob_dot(ky, ky))});
    } else {  // the anchor is y's Gram and norm as F32 inputs, as centred_gram gives them
      c.in["x"] = x;
      HostTensor ag{{T, T}, std::vector<float>(ky.begin(), ky.end()), false};
      const float an = static_cast<float>(std::sqrt(frob_dot(ky, ky)));
      const std::vector<double> agd = ag.d();
      const double nx = std::sqrt(frob_dot(kx, kx));
      c.ref["cka"] = expect({1}, {nx > 0 && an > 0 ? frob_dot(kx, agd) / (nx * an) : 0.0});
      c.in["anchor_gram"] = std::move(ag);
      c.in["anchor_norm"] = HostTensor{{1}, {an}, false};
    }
    c.terms = double(std::max(T, D)) + 16;
    c.cond = 4;  // (|mean| + sd) / sd of y's columns
    c.label = "T " + std::to_string(T) + " D " + std::to_string(D) + (constant ? " constant x" : "") +
              " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
  }
  return out;
}

// Vulkan-only helpers: copy (and its one-row broadcast), count_nonfinite, mean_rows.
std::vector<OpCase> copy_cases(bool broadcast) {
  const int64_t shapes[][2] = {{1, 1}, {3, 7}, {17, 64}, {65, 33}};
  ktest::Rng g = rng_for(broadcast ? 31 : 30);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes) {
    const int64_t R = sh[0], C = sh[1];
    OpCase c;
    c.pad = (i++ % 2) * 5;
    c.in["a"] = randn(g, {broadcast ? 1 : R, C});
    std::vector<double> ref(size_t(R * C));
    for (int64_t j = 0; j < R * C; ++j) ref[j] = c.t("a").v[broadcast ? j % C : j];
    if (broadcast) c.attrs["rows"] = std::to_string(R);
    c.ref["out"] = expect({R, C}, std::move(ref));
    c.terms = 0;  // exact
    c.label = std::to_string(R) + "x" + std::to_string(C) + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
  }
  return out;
}

std::vector<OpCase> nonfinite_cases() {
  const int64_t shapes[][2] = {{1, 1}, {7, 3}, {81, 128}, {300, 65}};
  ktest::Rng g = rng_for(32);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes)
    for (int dirty = 0; dirty < 2; ++dirty) {
      OpCase c;
      c.pad = (i++ % 2) * 2;
      HostTensor x = randn(g, {sh[0], sh[1]}, 1e30f);  // huge but finite
      int64_t n = 0;
      if (dirty) {
        for (size_t j = 0; j < x.v.size(); j += 37, ++n)
          x.v[j] = n % 3 == 0 ? NAN : n % 3 == 1 ? INFINITY : -INFINITY;
        if (std::isfinite(x.v.back())) {  // the view's last element too
          x.v.back() = NAN;
          ++n;
        }
      }
      c.in["x"] = x;
      c.ref["out"] = expect({1}, {double(n)});
      c.terms = 0;  // a count: exact
      c.label = std::to_string(sh[0]) + "x" + std::to_string(sh[1]) + (dirty ? " with NaN/Inf" : " finite") +
                " pad " + std::to_string(c.pad);
      out.push_back(std::move(c));
    }
  return out;
}

std::vector<OpCase> mean_rows_cases() {
  const int64_t shapes[][2] = {{1, 1}, {3, 7}, {17, 64}, {65, 33}, {300, 5}};
  ktest::Rng g = rng_for(33);
  std::vector<OpCase> out;
  int i = 0;
  for (auto& sh : shapes) {
    const int64_t R = sh[0], C = sh[1];
    OpCase c;
    c.pad = (i++ % 2) * 3;
    c.in["x"] = randn(g, {R, C}, 1.f, 0.5f);
    std::vector<double> ref(size_t(C), 0.0);
    for (int64_t j = 0; j < R * C; ++j) ref[j % C] += double(c.t("x").v[j]) / R;
    c.ref["out"] = expect({C}, std::move(ref));
    c.terms = double(R) + 2;
    c.label = std::to_string(R) + "x" + std::to_string(C) + " pad " + std::to_string(c.pad);
    out.push_back(std::move(c));
  }
  return out;
}

float eps_of(const OpCase& c) { return static_cast<float>(c.num("eps", 1e-6)); }
int64_t numel(const OpCase& c, const std::string& n) { return c.t(n).numel(); }

// ---- the table -----------------------------------------------------------------------------------
// One row per op (and per variant worth its own row). `cpu`: the kernels/kernels.h call;
// `vk`: the kernels/vulkan/ops.h call; either may be absent. The run-op registry backend runs
// every main row (no variant) of a registry op, from the same inputs and attributes.

#if EVLA_HAVE_VULKAN
// q, k, v of an attention case on the device: three inputs, or column slices of one fused qkv.
std::array<vk::Mat, 3> vk_attention_inputs(VkEnv& e, const cpu::AttentionShape& s) {
  if (!e.c.has("qkv")) return {e.in("q"), e.in("k"), e.in("v")};
  const uint32_t qw = s.heads * s.head_dim, kw = s.kv_heads * s.head_dim;
  vk::Mat f = e.in("qkv");
  return {f.col_slice(0, qw), f.col_slice(qw, kw), f.col_slice(qw + kw, kw)};
}
#define EVLA_OT_VK(...) __VA_ARGS__
#else
#define EVLA_OT_VK(...) nullptr
#endif

const std::vector<OpRow>& table() {
  static const std::vector<OpRow> rows = {
      {"linear", "", [] { return linear_cases(101, false); },
       [](CpuEnv& e) {
         const bool acc = e.c.flag("accumulate");
         Tensor x = e.in("x"), w = e.in("w");
         Tensor y = e.out("out", x.rows(), w.rows(), acc ? "y" : "");
         cpu::linear(e.pool, x, w, e.opt_vec("b"), y, epilogue(e.c), acc);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const bool acc = e.c.flag("accumulate");
         vk::Mat x = e.in("x"), w = e.in("w");
         vk::linear(e.cmd, x, w, e.opt_vec("b"), e.out("out", x.rows, w.rows, acc ? "y" : ""), epilogue(e.c), acc);
       })},
      {"linear", "F16 weights", linear_f16_cases, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         if (!e.ctx.device().storage_16bit) throw Unsupported("the device lacks 16-bit storage");
         const bool acc = e.c.flag("accumulate");
         vk::Mat x = e.in("x"), w = e.in_f16("w");
         vk::linear(e.cmd, x, w, e.opt_vec("b"), e.out("out", x.rows, w.rows, acc ? "y" : ""), epilogue(e.c), acc);
       })},
      {"linear", "explicit tiles", linear_tiles_cases, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         const vk::MatmulTiles tiles[] = {{16, 16, 4, 4, 16}, {32, 8, 1, 2, 32}, {8, 4, 3, 5, 8}};
         const bool acc = e.c.flag("accumulate");
         vk::Mat x = e.in("x"), w = e.in("w");
         vk::linear(e.cmd, x, w, e.opt_vec("b"), e.out("out", x.rows, w.rows, acc ? "y" : ""), epilogue(e.c), acc,
                    &tiles[e.c.integer("tiles")]);
       })},
      {"linear", "packed panels", [] { return linear_cases(103, true); },
       [](CpuEnv& e) {
         if (!cpu::panel_gemm_available()) throw Unsupported("this build has no panel kernel (AVX-512)");
         const bool acc = e.c.flag("accumulate");
         Tensor x = e.in("x"), w = e.in("w");
         float* panels = e.scratch(cpu::panel_floats(w.rows(), w.cols()));
         cpu::pack_panels(w.data, w.rows(), w.cols(), panels);
         Tensor y = e.out("out", x.rows(), w.rows(), acc ? "y" : "");
         cpu::linear(e.pool, x, w, e.opt_vec("b"), y, epilogue(e.c), acc, panels);
       },
       nullptr},
      {"attention", "", [] { return attention_cases(2, 256); },
       [](CpuEnv& e) {
         const cpu::AttentionShape s = attention_shape(e.c);
         const int64_t qw = int64_t{s.heads} * s.head_dim, kw = int64_t{s.kv_heads} * s.head_dim;
         Tensor q, k, v;
         if (e.c.has("qkv")) {
           Tensor f = e.in("qkv");
           q = f.col_slice(0, qw);
           k = f.col_slice(qw, kw);
           v = f.col_slice(qw + kw, kw);
         } else {
           q = e.in("q");
           k = e.in("k");
           v = e.in("v");
         }
         Tensor o = e.out("out", q.rows(), qw);
         cpu::attention(e.pool, q, k, v, o, s);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const cpu::AttentionShape s = attention_shape(e.c);
         const uint32_t qw = s.heads * s.head_dim;
         const auto [q, k, v] = vk_attention_inputs(e, s);
         vk::attention(e.cmd, q, k, v, e.out("out", q.rows, qw), s);
       })},
      {"attention", "small tiles: 16 KiB of shared memory", [] { return attention_cases(3, 80); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         const cpu::AttentionShape s = attention_shape(e.c);
         const uint32_t qw = s.heads * s.head_dim;
         const auto [q, k, v] = vk_attention_inputs(e, s);
         const vk::AttentionTiles t{64, 4, 8, uint32_t(s.head_dim + 15) / 16 * 16};
         vk::attention(e.cmd, q, k, v, e.out("out", q.rows, qw), s, &t);
       })},
      {"rmsnorm", "", [] { return norm_cases(5, Norm::Rms); },
       [](CpuEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         cpu::rmsnorm(e.pool, x, e.vec("w"), eps_of(e.c), y);
       },
       EVLA_OT_VK([](VkEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         vk::rmsnorm(e.cmd, x, e.vec("w"), eps_of(e.c), y);
       }),
       true},
      {"layernorm", "", [] { return norm_cases(6, Norm::Layer); },
       [](CpuEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         cpu::layernorm(e.pool, x, e.opt_vec("w"), e.opt_vec("b"), eps_of(e.c), y);
       },
       EVLA_OT_VK([](VkEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         vk::layernorm(e.cmd, x, e.opt_vec("w"), e.opt_vec("b"), eps_of(e.c), y);
       }),
       true},
      {"adaln_modulate", "", [] { return norm_cases(7, Norm::AdaLn); },
       [](CpuEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         cpu::adaln_modulate(e.pool, x, e.vec("shift"), e.vec("scale"), eps_of(e.c), y);
       },
       EVLA_OT_VK([](VkEnv& e) {
         auto [x, y] = e.in_out("x", "out");
         vk::adaln_modulate(e.cmd, x, e.vec("shift"), e.vec("scale"), eps_of(e.c), y);
       }),
       true},
      {"rope", "", rope_cases,
       [](CpuEnv& e) {
         const HostTensor& x = e.c.t("x");
         const int heads = e.c.integer("heads");
         Tensor y = e.out("out", x.rows(), x.cols(), "x");
         cpu::rope(e.pool, y, heads, int(x.cols() / heads), float(e.c.num("theta", 1e4)), e.c.integer("pos0"));
       },
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& x = e.c.t("x");
         const int heads = e.c.integer("heads");
         vk::rope(e.cmd, e.out("out", x.rows(), x.cols(), "x"), heads, int(x.cols() / heads),
                  float(e.c.num("theta", 1e4)), e.c.integer("pos0"));
       })},
      {"gelu_tanh", "", [] { return activation_cases(8, gelu_ref); },
       [](CpuEnv& e) { cpu::gelu_tanh(e.flat_out("out", numel(e.c, "x"), "x"), numel(e.c, "x")); },
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& x = e.c.t("x");
         vk::gelu_tanh(e.cmd, e.out("out", x.rows(), x.cols(), "x"));
       })},
      {"silu", "", [] { return activation_cases(9, silu_ref); },
       [](CpuEnv& e) { cpu::silu(e.flat_out("out", numel(e.c, "x"), "x"), numel(e.c, "x")); },
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& x = e.c.t("x");
         vk::silu(e.cmd, e.out("out", x.rows(), x.cols(), "x"));
       })},
      {"silu", "x -> out", [] { return activation_cases(10, silu_ref); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& x = e.c.t("x");
         vk::silu(e.cmd, e.in("x"), e.out("out", x.rows(), x.cols()));
       })},
      {"swiglu_mlp", "", [] { return mlp_cases(11, true); },
       [](CpuEnv& e) {
         const bool acc = e.c.flag("accumulate");
         Tensor x = e.in("x"), wg = e.in("w_gate"), wu = e.in("w_up"), wd = e.in("w_down");
         Tensor y = e.out("out", x.rows(), wd.rows(), acc ? "y" : "");
         cpu::swiglu_mlp(e.pool, x, wg, wu, wd, y, e.scratch(2 * x.rows() * wg.rows()), acc);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const bool acc = e.c.flag("accumulate");
         vk::Mat x = e.in("x"), wg = e.in("w_gate"), wu = e.in("w_up"), wd = e.in("w_down");
         vk::swiglu_mlp(e.cmd, x, wg, wu, wd, e.out("out", x.rows, wd.rows, acc ? "y" : ""),
                        e.scratch(2ull * x.rows * wg.rows), acc);
       })},
      {"gelu_mlp", "", [] { return mlp_cases(12, false); },
       [](CpuEnv& e) {
         const bool acc = e.c.flag("accumulate");
         Tensor x = e.in("x"), w1 = e.in("w1"), w2 = e.in("w2");
         Tensor y = e.out("out", x.rows(), w2.rows(), acc ? "y" : "");
         cpu::gelu_mlp(e.pool, x, w1, e.opt_vec("b1"), w2, e.opt_vec("b2"), y, e.scratch(x.rows() * w1.rows()), acc);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const bool acc = e.c.flag("accumulate");
         vk::Mat x = e.in("x"), w1 = e.in("w1"), w2 = e.in("w2");
         vk::gelu_mlp(e.cmd, x, w1, e.opt_vec("b1"), w2, e.opt_vec("b2"),
                      e.out("out", x.rows, w2.rows, acc ? "y" : ""), e.scratch(uint64_t(x.rows) * w1.rows), acc);
       })},
      {"gated_residual", "", [] { return binary_cases(14, Elt::Gated, false); },
       [](CpuEnv& e) {
         const HostTensor& x = e.c.t("x");
         Tensor o = e.out("out", x.rows(), x.cols(), "x");
         cpu::gated_residual(o, e.in("y"), e.vec("gate"));
       },
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& x = e.c.t("x");
         vk::gated_residual(e.cmd, e.out("out", x.rows(), x.cols(), "x"), e.in("y"), e.vec("gate"));
       })},
      {"add", "", [] { return binary_cases(15, Elt::Add, false); },
       [](CpuEnv& e) {
         const int64_t n = numel(e.c, "a");
         float* y = e.flat_out("out", n, e.c.in_place ? "a" : "");
         cpu::add(e.c.in_place ? y : e.vec("a"), e.vec("b"), y, n);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const int64_t n = numel(e.c, "a");
         vk::Buffer y = e.flat_out("out", n, e.c.in_place ? "a" : "");
         vk::add(e.cmd, e.c.in_place ? y : e.vec("a"), e.vec("b"), y, uint32_t(n));
       })},
      {"add", "2-D views", [] { return binary_cases(16, Elt::Add, true); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         auto [a, y] = e.in_out("a", "out");
         vk::add(e.cmd, a, e.in("b"), y);
       })},
      {"mul", "", [] { return binary_cases(17, Elt::Mul, true); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         auto [a, y] = e.in_out("a", "out");
         vk::mul(e.cmd, a, e.in("b"), y);
       })},
      {"silu_mul", "", [] { return binary_cases(18, Elt::SiluMul, true); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         auto [a, y] = e.in_out("a", "out");
         vk::silu_mul(e.cmd, a, e.in("b"), y);
       })},
      {"axpy", "", [] { return binary_cases(19, Elt::Axpy, true); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         auto [a, y] = e.in_out("a", "out");
         vk::axpy(e.cmd, a, e.in("b"), float(e.c.num("s")), y);
       })},
      {"copy", "", [] { return copy_cases(false); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& a = e.c.t("a");
         vk::copy(e.cmd, e.in("a"), e.out("out", a.rows(), a.cols()));
       })},
      {"copy", "one-row broadcast", [] { return copy_cases(true); }, nullptr,
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& a = e.c.t("a");
         vk::copy(e.cmd, e.in("a"), e.out("out", e.c.integer("rows"), a.cols()));
       })},
      {"count_nonfinite", "", nonfinite_cases, nullptr,
       EVLA_OT_VK([](VkEnv& e) { vk::count_nonfinite(e.cmd, e.in("x"), e.flat_out("out", 1)); })},
      {"mean_rows", "", mean_rows_cases, nullptr,
       EVLA_OT_VK([](VkEnv& e) { vk::mean_rows(e.cmd, e.in("x"), e.flat_out("out", e.c.t("x").cols())); })},
      {"euler_step", "", [] { return binary_cases(20, Elt::Euler, false); },
       [](CpuEnv& e) {
         const int64_t n = numel(e.c, "x");
         cpu::euler_step(e.flat_out("out", n, "x"), e.vec("v"), float(e.c.num("dt")), n);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const int64_t n = numel(e.c, "x");
         vk::euler_step(e.cmd, e.flat_out("out", n, "x"), e.vec("v"), float(e.c.num("dt")), uint32_t(n));
       })},
      {"ddim_step", "", [] { return binary_cases(21, Elt::Ddim, false); },
       [](CpuEnv& e) {
         const int64_t n = numel(e.c, "x");
         cpu::ddim_step(e.flat_out("out", n, "x"), e.vec("eps"), float(e.c.num("alpha_bar")),
                        float(e.c.num("alpha_bar_prev")), float(e.c.num("clip")), n);
       },
       EVLA_OT_VK([](VkEnv& e) {
         const int64_t n = numel(e.c, "x");
         vk::ddim_step(e.cmd, e.flat_out("out", n, "x"), e.vec("eps"), float(e.c.num("alpha_bar")),
                       float(e.c.num("alpha_bar_prev")), float(e.c.num("clip")), uint32_t(n));
       })},
      {"patch_embed", "", patch_embed_cases,
       [](CpuEnv& e) {
         const HostTensor& img = e.c.t("image");
         const std::vector<uint8_t> px(img.v.begin(), img.v.end());
         const int H = int(img.shape[0]), W = int(img.shape[1]), P = e.c.integer("patch");
         Tensor w = e.in("w"), pos = e.in("pos");
         Tensor o = e.out("out", pos.rows(), w.rows());
         cpu::patch_embed(e.pool, px.data(), H, W, P, w, e.opt_vec("b"), pos, o, e.scratch(pos.rows() * w.cols()));
       },
       EVLA_OT_VK([](VkEnv& e) {
         const HostTensor& img = e.c.t("image");
         const uint32_t H = uint32_t(img.shape[0]), W = uint32_t(img.shape[1]), P = e.c.integer("patch");
         vk::Mat w = e.in("w"), pos = e.in("pos");
         vk::patch_embed(e.cmd, e.bytes("image"), H, W, P, w, e.opt_vec("b"), pos, e.out("out", pos.rows, w.rows),
                         e.scratch(uint64_t(pos.rows) * w.cols));
       })},
      {"timestep_embedding", "", timestep_cases,
       [](CpuEnv& e) {
         const int dim = e.c.integer("dim");
         cpu::timestep_embedding(float(e.c.num("t")), dim, e.flat_out("out", dim));
       },
       EVLA_OT_VK([](VkEnv& e) {
         const int dim = e.c.integer("dim");
         vk::timestep_embedding(e.cmd, float(e.c.num("t")), uint32_t(dim), e.flat_out("out", dim));
       })},
      {"linear_cka", "", [] { return cka_cases(22, Cka::Linear); },
       [](CpuEnv& e) {
         Tensor x = e.in("x"), y = e.in("y");
         const double v = cpu::linear_cka(e.pool, x, y, e.scratch(cpu::linear_cka_scratch(x.rows(), x.cols())));
         *e.flat_out("cka", 1) = static_cast<float>(v);
       },
       EVLA_OT_VK([](VkEnv& e) {
         vk::Mat x = e.in("x"), y = e.in("y");
         vk::linear_cka(e.cmd, x, y, e.scratch(vk::cka_scratch_floats(x.rows, x.cols)), e.flat_out("cka", 1, "", 4));
       })},
      {"centred_gram", "", [] { return cka_cases(23, Cka::Gram); },
       [](CpuEnv& e) {
         Tensor x = e.in("x");
         double norm = 0;
         cpu::centred_gram(e.pool, x, e.flat_out("gram", x.rows() * x.rows()), &norm,
                           e.scratch(cpu::centred_gram_scratch(x.rows(), x.cols())));
         *e.flat_out("norm", 1) = static_cast<float>(norm);
       },
       EVLA_OT_VK([](VkEnv& e) {
         vk::Mat x = e.in("x");
         vk::centred_gram(e.cmd, x, e.flat_out("gram", int64_t{x.rows} * x.rows), e.flat_out("norm", 1, "", 4),
                          e.scratch(vk::cka_scratch_floats(x.rows, x.cols)));
       })},
      {"cka_with_anchor", "", [] { return cka_cases(24, Cka::Anchor); },
       [](CpuEnv& e) {
         Tensor x = e.in("x");
         const double v = cpu::cka_with_anchor(e.pool, x, e.vec("anchor_gram"), e.c.t("anchor_norm").v[0],
                                               e.scratch(cpu::cka_with_anchor_scratch(x.rows(), x.cols())));
         *e.flat_out("cka", 1) = static_cast<float>(v);
       },
       EVLA_OT_VK([](VkEnv& e) {
         vk::Mat x = e.in("x");
         vk::cka_with_anchor(e.cmd, x, e.vec("anchor_gram"), e.vec("anchor_norm"),
                             e.scratch(vk::cka_scratch_floats(x.rows, x.cols)), e.flat_out("cka", 1, "", 4));
       })},
  };
  return rows;
}

// Cases are built once per row (references included) and shared by the backends.
const std::vector<OpCase>& cases_of(const OpRow& row) {
  static std::map<std::string, std::vector<OpCase>> cache;
  auto it = cache.find(row.name());
  if (it == cache.end()) it = cache.emplace(row.name(), row.cases()).first;
  return it->second;
}

// The worst case per row on one backend (largest NMSE / tolerance), printed when the backend's
// test ends.
struct Summary {
  struct Stat {
    int cases = 0;
    double ratio = -1, nmse = 0, tol = 0;
    std::string at;
  };
  std::string backend;
  std::vector<std::pair<std::string, Stat>> rows;
  std::vector<std::string> notes;  // rows without this backend, or unsupported here
  void add(const std::string& row, const OpCase& c, const Verdict& v) {
    if (rows.empty() || rows.back().first != row) rows.emplace_back(row, Stat{});
    Stat& s = rows.back().second;
    ++s.cases;
    if (v.worst_ratio > s.ratio) s = Stat{s.cases, v.worst_ratio, v.worst_nmse, c.tolerance(), c.label};
  }
  std::string text() const {
    std::ostringstream o;
    o << "op table on " << backend << ": per row, the case closest to its tolerance\n";
    for (const auto& [name, s] : rows) {
      char line[320];
      std::snprintf(line, sizeof line, "  %-46s %3d cases  NMSE %8.1e  tol %8.1e  (%s)\n", name.c_str(),
                    s.cases, s.nmse, s.tol, s.at.c_str());
      o << line;
    }
    for (const auto& n : notes) o << "  " << n << "\n";
    return o.str();
  }
  // Every row that ran on this backend ran several shapes.
  void check_ran() const {
    CHECK(!rows.empty());
    for (const auto& [name, s] : rows) CHECK_MESSAGE(s.cases >= 3, name << " ran " << s.cases << " cases");
  }
};

// Runs every case of `row` through `run`, turning problems and exceptions into failed checks;
// accuracy misses the row lists as a known issue of this backend are printed instead.
template <class Run>
void run_row(const OpRow& row, const std::vector<OpCase>& cases, const std::string& backend,
             Summary& sum, Run&& run) {
  std::set<const KnownIssue*> seen;
  for (const OpCase& c : cases) {
    if (!c.cpu && backend != "vulkan") continue;
    Verdict v;
    try {
      v = run(c);
    } catch (const Unsupported& u) {
      sum.notes.push_back(row.name() + ": skipped (" + u.what() + ")");
      return;
    } catch (const std::exception& ex) {
      v.problems.push_back(where(row, c, backend) + ": threw: " + ex.what());
      v.worst_ratio = INFINITY;
    }
    for (const auto& p : v.problems) FAIL_CHECK(p);
    const KnownIssue* known = nullptr;
    for (const KnownIssue& k : row.known)
      if (k.backend == backend && c.label.rfind(k.case_prefix, 0) == 0) known = &k;
    for (const auto& p : v.accuracy) {
      if (known) {
        sum.notes.push_back("KNOWN ISSUE, not failing: " + p + " (" + known->why + ")");
        seen.insert(known);
      } else {
        FAIL_CHECK(p);
      }
    }
    sum.add(row.name(), c, v);
  }
  for (const KnownIssue& k : row.known)
    if (k.backend == backend && !seen.count(&k))
      sum.notes.push_back(row.name() + ": the known issue of cases '" + k.case_prefix + "*' on " + backend +
                          " no longer shows: remove it from the row");
}

ThreadPool& cpu_pool() {
  static ThreadPool pool(3);  // 3 threads on any machine: uneven splits
  return pool;
}
ThreadPool& cpu_pool2() {
  static ThreadPool pool(2);  // even splits
  return pool;
}

}  // namespace

TEST_CASE("op table: cpu kernels (kernels/kernels.h) against float64 references") {
  Summary sum{"cpu (3 threads, and 2 threads)", {}, {}};
  for (const OpRow& row : table()) {
    if (!row.cpu) {
      sum.notes.push_back(row.name() + ": no CPU kernel");
      continue;
    }
    run_row(row, cases_of(row), "cpu", sum, [&](const OpCase& c) {
      // Each case on 3 threads, then on 2; one verdict.
      Verdict v = run_cpu(row, c, cpu_pool());
      const Verdict v2 = run_cpu(row, c, cpu_pool2(), "cpu (2 threads)");
      v.problems.insert(v.problems.end(), v2.problems.begin(), v2.problems.end());
      v.accuracy.insert(v.accuracy.end(), v2.accuracy.begin(), v2.accuracy.end());
      v.worst_nmse = std::max(v.worst_nmse, v2.worst_nmse);
      v.worst_ratio = std::max(v.worst_ratio, v2.worst_ratio);
      return v;
    });
  }
  MESSAGE(sum.text());
  sum.check_ran();
}

TEST_CASE("op table: cpu through the run-op registry (cpu::run_named_op) against float64 references") {
  ThreadPool pool(1);  // evla run-op's default
  Summary sum{"the run-op registry (1 thread)", {}, {}};
  const auto names = cpu::op_names();
  for (const OpRow& row : table()) {
    if (!row.variant.empty() || std::find(names.begin(), names.end(), row.op) == names.end()) continue;
    run_row(row, cases_of(row), "run-op registry", sum, [&](const OpCase& c) { return run_registry(row, c, pool); });
  }
  MESSAGE(sum.text());
  sum.check_ran();
}

TEST_CASE("op table: every op of the run-op registry has a row with a CPU kernel") {
  std::set<std::string> rows_with_cpu, all_rows;
  for (const OpRow& row : table()) {
    all_rows.insert(row.op);
    if (row.cpu && row.variant.empty()) rows_with_cpu.insert(row.op);
  }
  const auto names = cpu::op_names();
  CHECK(names.size() >= 19);
  for (const auto& n : names)
    CHECK_MESSAGE(rows_with_cpu.count(n), "registry op '" << n << "' has no op table row with a CPU kernel");
  // A row with a CPU kernel names a registry op (a typo would silently skip the registry backend).
  for (const OpRow& row : table())
    if (row.cpu)
      CHECK_MESSAGE(std::find(names.begin(), names.end(), row.op) != names.end(),
                    "op table row '" << row.name() << "' has a CPU kernel but is not a registry op");
}

TEST_CASE("op table: the harness fails a wrong value, an unwritten element, a write past the output and a written input") {
  // A correct linear entry, then four broken ones; each broken one must give a problem.
  const OpRow& good = table()[0];
  REQUIRE(good.op == "linear");
  const auto& all = cases_of(good);
  auto it = std::find_if(all.begin(), all.end(),
                         [](const OpCase& k) { return k.label.rfind("M 3 N 130 K 257", 0) == 0; });
  REQUIRE(it != all.end());
  const OpCase& c = *it;
  CHECK(run_cpu(good, c, cpu_pool()).passed());
  auto broken = [&](std::function<void(CpuEnv&, Tensor&)> spoil) {
    OpRow r = good;
    r.cpu = [&good, spoil](CpuEnv& e) {
      good.cpu(e);
      Tensor y = e.outs.at("out").view();
      spoil(e, y);
    };
    const Verdict v = run_cpu(r, c, cpu_pool());
    std::vector<std::string> all = v.problems;
    all.insert(all.end(), v.accuracy.begin(), v.accuracy.end());
    return all;
  };
  const auto perturbed = broken([](CpuEnv&, Tensor& y) {
    for (int64_t i = 0; i < y.rows(); ++i)
      for (int64_t j = 0; j < y.cols(); ++j) y.row(i)[j] *= 1.01f;
  });
  const auto unwritten = broken([](CpuEnv&, Tensor& y) { y.row(y.rows() - 1)[y.cols() - 1] = 0.f; });
  const auto past_end = broken([](CpuEnv&, Tensor& y) { y.row(y.rows() - 1)[y.cols()] = 1.f; });
  const auto input_written = broken([](CpuEnv& e, Tensor&) { e.ins.at("x").data()[0] += 1.f; });
  REQUIRE(perturbed.size() == 1);
  CHECK(perturbed[0].find("NMSE") != std::string::npos);
  REQUIRE(unwritten.size() == 1);
  CHECK(unwritten[0].find("NMSE") != std::string::npos);
  REQUIRE(!past_end.empty());
  CHECK(past_end[0].find("guard floats around output 'out'") != std::string::npos);
  REQUIRE(!input_written.empty());
  CHECK(input_written[0].find("input 'x' changed") != std::string::npos);
}

#if EVLA_HAVE_VULKAN
EVLA_VK_TEST("vulkan: op table: Vulkan kernels (kernels/vulkan/ops.h) against float64 references") {
  vk::testing::Scope scope;
  vk::Context& ctx = scope.ctx;
  struct Restore {
    vk::Context& c;
    ~Restore() { c.set_use_subgroups(true); }
  } restore{ctx};
  Summary sum{"vulkan (" + ctx.device().name + ")", {}, {}};
  for (const OpRow& row : table()) {
    if (!row.vk) {
      sum.notes.push_back(row.name() + ": no Vulkan kernel");
      continue;
    }
    // Norm rows run with each reduction the device has (subgroups, shared memory).
    std::vector<bool> modes = {true};
    ctx.set_use_subgroups(true);
    if (row.both_reductions && ctx.subgroups()) modes.push_back(false);
    for (bool sg : modes) {
      ctx.set_use_subgroups(sg);
      OpRow r = row;
      if (row.both_reductions)
        r.variant += std::string(r.variant.empty() ? "" : ", ") +
                     (ctx.subgroups() ? "subgroup sums" : "shared-memory sums");
      run_row(r, cases_of(row), "vulkan", sum, [&](const OpCase& c) { return run_vk(r, c, ctx, "vulkan"); });
    }
  }
  MESSAGE(sum.text());
  sum.check_ran();
}

EVLA_VK_TEST("vulkan: op table: the harness fails a device write past an output and a written input") {
  vk::testing::Scope scope;
  auto row = std::find_if(table().begin(), table().end(),
                          [](const OpRow& r) { return r.name() == "add (2-D views)"; });
  REQUIRE(row != table().end());
  const auto& all = cases_of(*row);
  auto c = std::find_if(all.begin(), all.end(),
                        [](const OpCase& k) { return !k.in_place && k.label.rfind("257x65", 0) == 0; });
  REQUIRE(c != all.end());
  CHECK(run_vk(*row, *c, scope.ctx, "vulkan").passed());
  OpRow broken = *row;
  broken.vk = [good = row->vk](VkEnv& e) {
    good(e);
    const VkBuf &out = e.outs.at("out"), &a = e.ins.at("a");
    const vk::Mat first_out = out.view().row_slice(0, 1).col_slice(0, 1);
    vk::copy(e.cmd, first_out, vk::Mat(out.whole.sub_floats(uint64_t(out.l.size() - 1), 1), 1, 1));
    vk::copy(e.cmd, first_out, a.view().row_slice(0, 1).col_slice(0, 1));
  };
  const Verdict v = run_vk(broken, *c, scope.ctx, "vulkan");
  REQUIRE(v.problems.size() == 2);
  CHECK(v.problems[0].find("1 guard floats around output 'out' changed") != std::string::npos);
  CHECK(v.problems[1].find("input 'a' changed (1 floats)") != std::string::npos);
}

TEST_CASE("op table: every op of kernels/vulkan/ops.h has a row with a Vulkan entry") {
  // The recording functions of ops.h: "void name(Cmd& cmd, ...".
  std::ifstream f(test::source_dir() + "/kernels/vulkan/ops.h");
  REQUIRE(f.good());
  std::stringstream text;
  text << f.rdbuf();
  const std::string s = text.str();
  const std::regex decl(R"(\bvoid\s+(\w+)\s*\(\s*Cmd\s*&)");
  std::set<std::string> ops;
  for (auto it = std::sregex_iterator(s.begin(), s.end(), decl); it != std::sregex_iterator(); ++it)
    ops.insert((*it)[1].str());
  CHECK(ops.size() >= 20);
  std::set<std::string> with_vk;
  for (const OpRow& row : table())
    if (row.vk) with_vk.insert(row.op);
  for (const auto& op : ops)
    CHECK_MESSAGE(with_vk.count(op), "ops.h op '" << op << "' has no op table row with a Vulkan entry");
}
#endif
