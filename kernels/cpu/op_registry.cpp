// Named-op dispatch (see op_registry.h and docs/RUN_OP.md). This is tool code, not a step: it
// allocates its outputs and scratch freely.
#include "kernels/cpu/op_registry.h"

#include <cmath>
#include <cstdlib>
#include <functional>
#include <initializer_list>
#include <set>

#include "kernels/kernels.h"
#include "core/checked_input.h"
#include "core/error.h"

namespace evla::cpu {
namespace {

std::string shape_str(const Tensor& t) {
  std::string s = "[";
  for (int i = 0; i < t.ndim; ++i) s += (i ? ", " : "") + std::to_string(t.shape[i]);
  return s + "]";
}

// Tracks which inputs and attributes an op used, so leftovers can be reported.
class Ctx {
 public:
  Ctx(const std::string& op, const OpInputs& in, const OpAttrs& at, ThreadPool& pool)
      : op_(op), in_(in), at_(at), pool_(pool) {}

  ThreadPool& pool() { return pool_; }
  [[noreturn]] void fail(const std::string& msg) const { throw Error("run-op " + op_ + ": " + msg); }

  // Limits of the attributes (docs/RUN_OP.md): counts and sizes keep every product in int64,
  // scalars keep the kernels' arithmetic finite.
  static constexpr int64_t kMaxHeads = 1 << 16, kMaxDim = 1 << 20, kMaxPos = 1 << 24;
  static constexpr double kMaxScalar = 1e6;
  static constexpr double kMinEps = 1e-30;

  bool has(const std::string& name) const { return in_.count(name) != 0; }
  // A 2-D view: 1-D [n] becomes [1, n]; more dims fold the leading ones (contiguous only).
  Tensor t2(const std::string& name) {
    Tensor t = raw(name);
    if (t.ndim == 2) return t;
    if (t.ndim == 1) return Tensor(t.data, {1, t.shape[0]});
    if (!t.contiguous()) fail("tensor '" + name + "' must be contiguous");
    // The leading extents cannot be recovered from numel / cols when the last one is 0.
    if (t.cols() == 0) fail("tensor '" + name + "' has shape " + shape_str(t) + ": an empty last dimension");
    return Tensor(t.data, {t.numel() / t.cols(), t.cols()});
  }
  Tensor raw(const std::string& name) {
    auto it = in_.find(name);
    if (it == in_.end()) fail("missing input tensor '" + name + "'");
    used_in_.insert(name);
    return it->second;
  }
  // A vector of exactly n floats (any shape with n elements).
  const float* vec(const std::string& name, int64_t n) {
    Tensor t = raw(name);
    if (t.numel() != n || !t.contiguous())
      fail("tensor '" + name + "' has shape " + shape_str(t) + ", expected " +
           std::to_string(n) + " contiguous values");
    return t.data;
  }
  const float* opt_vec(const std::string& name, int64_t n) { return has(name) ? vec(name, n) : nullptr; }
  void expect(const std::string& name, const Tensor& t, int64_t rows, int64_t cols) {
    if (t.rows() != rows || t.cols() != cols)
      fail("tensor '" + name + "' has shape " + shape_str(t) + ", expected [" +
           std::to_string(rows) + ", " + std::to_string(cols) + "]");
  }

  const std::string* attr(const std::string& key) {
    auto it = at_.find(key);
    if (it == at_.end()) return nullptr;
    used_at_.insert(key);
    return &it->second;
  }
  // Every number goes through the one checked parser: the whole string, finite, in [lo, hi].
  double num(const std::string& key, double def, double lo, double hi, bool required = false) {
    const std::string* v = attr(key);
    if (!v) {
      if (required) fail("missing attribute '" + key + "'");
      return def;
    }
    try {
      return parse_float(*v, "attribute '" + key + "'", lo, hi);
    } catch (const Error& e) {
      fail(e.what());
    }
  }
  int64_t integer(const std::string& key, int64_t def, int64_t lo, int64_t hi, bool required = false) {
    const std::string* v = attr(key);
    if (!v) {
      if (required) fail("missing attribute '" + key + "'");
      return def;
    }
    try {
      return parse_int(*v, "attribute '" + key + "'", lo, hi);
    } catch (const Error& e) {
      fail(e.what());
    }
  }
  bool flag(const std::string& key, bool def) {
    const std::string* v = attr(key);
    if (!v) return def;
    if (*v == "1" || *v == "true") return true;
    if (*v == "0" || *v == "false") return false;
    fail("attribute '" + key + "' = '" + excerpt(*v) + "' must be 0, 1, true or false");
  }

  void check_leftovers() const {
    for (const auto& [k, v] : in_)
      if (!used_in_.count(k)) fail("unknown input tensor '" + k + "'");
    for (const auto& [k, v] : at_)
      if (!used_at_.count(k)) fail("unknown attribute '" + k + "'");
  }

 private:
  std::string op_;
  const OpInputs& in_;
  const OpAttrs& at_;
  ThreadPool& pool_;
  std::set<std::string> used_in_, used_at_;
};

// Element count of an output or scratch buffer: the product checked for overflow and bounded
// (2^31 floats, 8 GiB), so a huge input shape is an Error, not a wrapped size or a bad_alloc.
constexpr int64_t kMaxBufferElements = int64_t{1} << 31;
size_t buffer_elements(std::initializer_list<int64_t> dims) {
  int64_t n = 1;
  for (int64_t d : dims)
    if (!checked_mul(n, d, n) || n > kMaxBufferElements)
      throw Error("run-op: a buffer of more than " + std::to_string(kMaxBufferElements) +
                  " values would be needed (the input shapes are too large)");
  return static_cast<size_t>(n);
}

OpTensor make(std::vector<int64_t> shape) {
  int64_t n = 1;
  for (int64_t s : shape) n = static_cast<int64_t>(buffer_elements({n, s}));
  return OpTensor{std::move(shape), std::vector<float>(static_cast<size_t>(n), 0.f)};
}
OpTensor copy_of(const Tensor& t) {  // 2-D t -> contiguous copy
  OpTensor o = make({t.rows(), t.cols()});
  for (int64_t r = 0; r < t.rows(); ++r)
    std::copy(t.row(r), t.row(r) + t.cols(), o.data.data() + r * t.cols());
  return o;
}
Tensor view(OpTensor& o) {
  if (o.shape.size() == 1) return Tensor(o.data.data(), {1, o.shape[0]});
  return Tensor(o.data.data(), {o.shape[0], o.shape[1]});
}
// Contiguous copy of any input, keeping its shape (elementwise ops).
OpTensor copy_any(const Tensor& t) {
  OpTensor o;
  o.shape.assign(t.shape, t.shape + t.ndim);
  o.data.resize(static_cast<size_t>(t.numel()));
  if (t.contiguous()) {
    std::copy(t.data, t.data + t.numel(), o.data.data());
  } else if (t.ndim == 2) {
    for (int64_t r = 0; r < t.rows(); ++r)
      std::copy(t.row(r), t.row(r) + t.cols(), o.data.data() + r * t.cols());
  } else {
    throw Error("run-op: non-contiguous input of rank " + std::to_string(t.ndim));
  }
  return o;
}

Epilogue parse_epilogue(Ctx& c) {
  const std::string* e = c.attr("epilogue");
  if (!e || *e == "none") return Epilogue::None;
  if (*e == "gelu") return Epilogue::Gelu;
  if (*e == "silu") return Epilogue::Silu;
  c.fail("attribute 'epilogue' = '" + excerpt(*e) + "' must be none, gelu or silu");
}

// Output "out" starting as a copy of input "y" when accumulating, else zeros.
OpTensor start_output(Ctx& c, bool accumulate, int64_t rows, int64_t cols) {
  if (!accumulate) return make({rows, cols});
  Tensor y0 = c.t2("y");
  c.expect("y", y0, rows, cols);
  return copy_of(y0);
}

using OpFn = std::function<OpOutputs(Ctx&)>;

const std::vector<std::pair<std::string, OpFn>>& table() {
  static const std::vector<std::pair<std::string, OpFn>> ops = {
      {"linear", [](Ctx& c) {
         Tensor x = c.t2("x"), w = c.t2("w");
         const float* b = c.opt_vec("b", w.rows());
         const Epilogue ep = parse_epilogue(c);
         const bool acc = c.flag("accumulate", false);
         OpTensor out = start_output(c, acc, x.rows(), w.rows());
         Tensor y = view(out);
         linear(c.pool(), x, w, b, y, ep, acc);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"attention", [](Ctx& c) {
         AttentionShape s;
         s.heads = static_cast<int>(c.integer("heads", 0, 1, Ctx::kMaxHeads, true));
         s.kv_heads = static_cast<int>(c.integer("kv_heads", s.heads, 1, s.heads));
         if (s.heads % s.kv_heads != 0)
           c.fail("attribute 'heads' (" + std::to_string(s.heads) + ") must be a multiple of 'kv_heads' (" +
                  std::to_string(s.kv_heads) + ")");
         s.causal = c.flag("causal", false);
         s.scale = static_cast<float>(c.num("scale", 0.0, 0.0, Ctx::kMaxScalar));
         Tensor q, k, v;
         if (c.has("qkv")) {
           Tensor qkv = c.t2("qkv");
           const int64_t parts = int64_t{s.heads} + 2 * int64_t{s.kv_heads};
           if (qkv.cols() % parts != 0)
             c.fail("qkv has " + std::to_string(qkv.cols()) +
                    " columns, not a multiple of heads + 2*kv_heads");
           s.head_dim = static_cast<int>(c.integer("head_dim", qkv.cols() / parts, 1, Ctx::kMaxDim));
           const int64_t qw = int64_t{s.heads} * s.head_dim, kw = int64_t{s.kv_heads} * s.head_dim;
           c.expect("qkv", qkv, qkv.rows(), qw + 2 * kw);
           q = qkv.col_slice(0, qw);
           k = qkv.col_slice(qw, kw);
           v = qkv.col_slice(qw + kw, kw);
         } else {
           q = c.t2("q");
           k = c.t2("k");
           v = c.t2("v");
           if (q.cols() % s.heads != 0)
             c.fail("q has " + std::to_string(q.cols()) + " columns, not a multiple of heads");
           s.head_dim = static_cast<int>(c.integer("head_dim", q.cols() / s.heads, 1, Ctx::kMaxDim));
         }
         OpTensor out = make({q.rows(), q.cols()});
         Tensor o = view(out);
         attention(c.pool(), q, k, v, o, s);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"rmsnorm", [](Ctx& c) {
         Tensor x = c.t2("x");
         const float* w = c.vec("w", x.cols());
         const float eps = static_cast<float>(c.num("eps", 1e-6, Ctx::kMinEps, 1.0));
         OpTensor out = make({x.rows(), x.cols()});
         Tensor y = view(out);
         rmsnorm(c.pool(), x, w, eps, y);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"layernorm", [](Ctx& c) {
         Tensor x = c.t2("x");
         const float* w = c.opt_vec("w", x.cols());
         const float* b = c.opt_vec("b", x.cols());
         const float eps = static_cast<float>(c.num("eps", 1e-6, Ctx::kMinEps, 1.0));
         OpTensor out = make({x.rows(), x.cols()});
         Tensor y = view(out);
         layernorm(c.pool(), x, w, b, eps, y);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"adaln_modulate", [](Ctx& c) {
         Tensor x = c.t2("x");
         const float* sh = c.vec("shift", x.cols());
         const float* sc = c.vec("scale", x.cols());
         const float eps = static_cast<float>(c.num("eps", 1e-6, Ctx::kMinEps, 1.0));
         OpTensor out = make({x.rows(), x.cols()});
         Tensor y = view(out);
         adaln_modulate(c.pool(), x, sh, sc, eps, y);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"rope", [](Ctx& c) {
         Tensor x = c.t2("x");
         const int heads = static_cast<int>(c.integer("heads", 0, 1, Ctx::kMaxHeads, true));
         if (x.cols() % heads != 0)
           c.fail("x has " + std::to_string(x.cols()) + " columns, not a multiple of heads");
         const int hd = static_cast<int>(c.integer("head_dim", x.cols() / heads, 1, Ctx::kMaxDim));
         // theta < 1 makes the inverse frequencies grow with the dimension (and <= 0 has no log).
         const float theta = static_cast<float>(c.num("theta", 10000.0, 1.0, 1e12));
         const int pos0 = static_cast<int>(c.integer("pos0", 0, 0, Ctx::kMaxPos));
         OpTensor out = copy_of(x);
         Tensor y = view(out);
         rope(c.pool(), y, heads, hd, theta, pos0);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"gelu_tanh", [](Ctx& c) {
         OpTensor out = copy_any(c.raw("x"));
         gelu_tanh(out.data.data(), static_cast<int64_t>(out.data.size()));
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"silu", [](Ctx& c) {
         OpTensor out = copy_any(c.raw("x"));
         silu(out.data.data(), static_cast<int64_t>(out.data.size()));
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"swiglu_mlp", [](Ctx& c) {
         Tensor x = c.t2("x"), wg = c.t2("w_gate"), wu = c.t2("w_up"), wd = c.t2("w_down");
         const bool acc = c.flag("accumulate", false);
         OpTensor out = start_output(c, acc, x.rows(), wd.rows());
         Tensor y = view(out);
         std::vector<float> scratch(buffer_elements({2, x.rows(), wg.rows()}));
         swiglu_mlp(c.pool(), x, wg, wu, wd, y, scratch.data(), acc);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"gelu_mlp", [](Ctx& c) {
         Tensor x = c.t2("x"), w1 = c.t2("w1"), w2 = c.t2("w2");
         const float* b1 = c.opt_vec("b1", w1.rows());
         const float* b2 = c.opt_vec("b2", w2.rows());
         const bool acc = c.flag("accumulate", false);
         OpTensor out = start_output(c, acc, x.rows(), w2.rows());
         Tensor y = view(out);
         std::vector<float> scratch(buffer_elements({x.rows(), w1.rows()}));
         gelu_mlp(c.pool(), x, w1, b1, w2, b2, y, scratch.data(), acc);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"gated_residual", [](Ctx& c) {
         Tensor x = c.t2("x"), y = c.t2("y");
         c.expect("y", y, x.rows(), x.cols());
         const float* g = c.vec("gate", x.cols());
         OpTensor out = copy_of(x);
         Tensor o = view(out);
         gated_residual(o, y, g);
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"add", [](Ctx& c) {
         Tensor a = c.raw("a");
         OpTensor out = copy_any(a);
         const float* b = c.vec("b", a.numel());
         add(out.data.data(), b, out.data.data(), a.numel());
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"patch_embed", [](Ctx& c) {
         Tensor img = c.raw("image");
         if (img.ndim != 3 || img.shape[2] != 3 || !img.contiguous())
           c.fail("tensor 'image' has shape " + shape_str(img) + ", expected [H, W, 3]");
         std::vector<uint8_t> pix(static_cast<size_t>(img.numel()));
         for (int64_t i = 0; i < img.numel(); ++i) {
           const float p = img.data[i];
           if (!(p >= 0.f && p <= 255.f) || p != std::floor(p))
             c.fail("tensor 'image' holds " + std::to_string(p) + ", not an integer in 0..255");
           pix[static_cast<size_t>(i)] = static_cast<uint8_t>(p);
         }
         const int patch = static_cast<int>(c.integer("patch", 0, 1, 1 << 16, true));
         Tensor w = c.t2("w"), pos = c.t2("pos");
         const float* b = c.opt_vec("b", w.rows());
         const int H = static_cast<int>(img.shape[0]), W = static_cast<int>(img.shape[1]);
         if (patch <= 0 || H % patch || W % patch) c.fail("image sides not divisible by patch");
         const int64_t np = int64_t{H / patch} * (W / patch);
         OpTensor out = make({np, w.rows()});
         Tensor o = view(out);
         std::vector<float> scratch(buffer_elements({np, patch, patch, 3}));
         patch_embed(c.pool(), pix.data(), H, W, patch, w, b, pos, o, scratch.data());
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"timestep_embedding", [](Ctx& c) {
         const float t = static_cast<float>(c.num("t", 0.0, -Ctx::kMaxScalar, Ctx::kMaxScalar, true));
         const int64_t dim = c.integer("dim", 0, 2, Ctx::kMaxDim, true);
         if (dim <= 0 || dim % 2) c.fail("attribute 'dim' must be even and positive");
         OpTensor out = make({dim});
         timestep_embedding(t, static_cast<int>(dim), out.data.data());
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"euler_step", [](Ctx& c) {
         Tensor x = c.raw("x");
         OpTensor out = copy_any(x);
         const float* v = c.vec("v", x.numel());
         euler_step(out.data.data(), v, static_cast<float>(c.num("dt", 0.0, -Ctx::kMaxScalar, Ctx::kMaxScalar, true)),
                    x.numel());
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"ddim_step", [](Ctx& c) {
         Tensor x = c.raw("x");
         OpTensor out = copy_any(x);
         const float* e = c.vec("eps", x.numel());
         // alpha_bar in (0, 1]: the step divides by sqrt(alpha_bar) and takes sqrt(1 - alpha_bar).
         const float a = static_cast<float>(c.num("alpha_bar", 0.0, Ctx::kMinEps, 1.0, true));
         const float ap = static_cast<float>(c.num("alpha_bar_prev", 0.0, Ctx::kMinEps, 1.0, true));
         const float clip = static_cast<float>(c.num("clip", 0.0, 0.0, Ctx::kMaxScalar));
         ddim_step(out.data.data(), e, a, ap, clip, x.numel());
         return OpOutputs{{"out", std::move(out)}};
       }},
      {"linear_cka", [](Ctx& c) {
         Tensor x = c.t2("x"), y = c.t2("y");
         buffer_elements({x.rows(), x.rows()});  // the scratch holds Gram matrices
         std::vector<float> scratch(static_cast<size_t>(linear_cka_scratch(x.rows(), x.cols())) + 2);
         const double v = linear_cka(c.pool(), x, y, scratch.data());
         OpTensor out = make({1});
         out.data[0] = static_cast<float>(v);
         return OpOutputs{{"cka", std::move(out)}};
       }},
      {"centred_gram", [](Ctx& c) {
         Tensor x = c.t2("x");
         buffer_elements({x.rows(), x.rows()});  // the scratch holds a Gram matrix
         std::vector<float> scratch(static_cast<size_t>(centred_gram_scratch(x.rows(), x.cols())) + 2);
         OpTensor gram = make({x.rows(), x.rows()});
         double norm = 0;
         centred_gram(c.pool(), x, gram.data.data(), &norm, scratch.data());
         OpTensor n = make({1});
         n.data[0] = static_cast<float>(norm);
         return OpOutputs{{"gram", std::move(gram)}, {"norm", std::move(n)}};
       }},
      {"cka_with_anchor", [](Ctx& c) {
         Tensor x = c.t2("x");
         const float* g = c.vec("anchor_gram", static_cast<int64_t>(buffer_elements({x.rows(), x.rows()})));
         const float* n = c.vec("anchor_norm", 1);
         buffer_elements({x.rows(), x.rows()});  // the scratch holds a Gram matrix
         std::vector<float> scratch(static_cast<size_t>(cka_with_anchor_scratch(x.rows(), x.cols())) + 2);
         const double v = cka_with_anchor(c.pool(), x, g, n[0], scratch.data());
         OpTensor out = make({1});
         out.data[0] = static_cast<float>(v);
         return OpOutputs{{"cka", std::move(out)}};
       }},
  };
  return ops;
}

}  // namespace

std::vector<std::string> op_names() {
  std::vector<std::string> n;
  for (const auto& [name, fn] : table()) n.push_back(name);
  return n;
}

OpOutputs run_named_op(const std::string& name, const OpInputs& inputs, const OpAttrs& attrs,
                       ThreadPool& pool) {
  for (const auto& [n, fn] : table()) {
    if (n != name) continue;
    Ctx c(name, inputs, attrs, pool);
    OpOutputs out = fn(c);
    c.check_leftovers();
    return out;
  }
  std::string all;
  for (const auto& n : op_names()) all += (all.empty() ? "" : ", ") + n;
  throw Error("run-op: unknown op '" + name + "' (known: " + all + ")");
}

}  // namespace evla::cpu
