// The op table (tests/test_op_table.cpp): the case and row types, the one error metric with its
// tolerance model, and the float64 references of the ops. Header-only; include only from tests.
//
// Metric: NMSE = sum_i (y_i - ref_i)^2 / sum_i ref_i^2, for every row and backend. Why NMSE
// rather than the max-norm relative error: the squared error of correct F32 arithmetic grows
// linearly with the number of roundings behind an output (a K-term dot product: ~K u^2/6 on
// random data), so a tolerance can be derived from the op's arithmetic, and the long-reduction
// outliers that make a max-norm bound loose average out. It still catches a single wrong element:
// one output off by its own size among n gives NMSE ~1/n, far above every tolerance here.
//
// Tolerance of a case (one formula for every row):
//   NMSE <= kSlack * u^2 * terms * cond^2
// u = 2^-24 (F32); terms = the longest chain of F32 roundings behind an output (K + a few for a
// dot product, the row length for a row statistic, a few for an elementwise op, 0 for a copy);
// cond = how much the op amplifies relative rounding errors: the ratio of its intermediates to
// its output (a row mean far from zero before centring), or the size of a value whose absolute
// error becomes the output's relative error (an angle before sin/cos, a logit before the
// softmax); 1 otherwise. kSlack covers the spread of the statistic and the few-ulp exp/tanh
// approximations. An input a kernel stores narrower than F32 (F16 weights) holds values of that
// format, so its reference is exact and the F32 bound applies (F16 storage, F32 arithmetic).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <iterator>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels/cpu/op_registry.h"
#include "kernels/kernels.h"
#include "tests/test_kernels_common.h"

namespace evla::optable {

constexpr double kU = 0x1p-24;  // F32 unit roundoff
constexpr double kSlack = 16;

// NMSE of y against ref (sum y^2 when ref is all zeros); infinite on a non-finite y or a size
// mismatch.
inline double nmse(const std::vector<float>& y, const std::vector<double>& ref) {
  if (y.size() != ref.size()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < y.size(); ++i) {
    if (!std::isfinite(y[i])) return INFINITY;
    const double d = double(y[i]) - ref[i];
    num += d * d;
    den += ref[i] * ref[i];
  }
  return den > 0 ? num / den : num;
}

// An input of a case: F32 values, row-major, with the shape the run-op registry gets.
struct HostTensor {
  std::vector<int64_t> shape;
  std::vector<float> v;
  bool matrix = false;  // a 2-D matrix operand: stored with the case's row padding
  int64_t numel() const { return static_cast<int64_t>(v.size()); }
  int64_t cols() const { return shape.empty() ? 1 : shape.back(); }
  int64_t rows() const { return cols() ? numel() / cols() : 0; }
  std::vector<double> d() const { return std::vector<double>(v.begin(), v.end()); }
};

struct Expected {
  std::vector<int64_t> shape;  // as the run-op registry returns it
  std::vector<double> v;
};

// One shape of one op: inputs and attributes named as in docs/RUN_OP.md, and the float64
// reference of every output.
struct OpCase {
  std::string label;  // shape and attributes, for messages
  std::map<std::string, HostTensor> in;
  cpu::OpAttrs attrs;
  std::map<std::string, Expected> ref;
  double terms = 1, cond = 1;  // the tolerance model (top of this file)
  int64_t pad = 0;         // row padding of 2-D outputs; matrix inputs get in_pad (gaps hold sentinels)
  bool in_place = false;   // the kernel writes its output over its input ("y may alias x")
  bool cpu = true;         // false: a combination only the Vulkan kernel takes

  double tolerance() const { return kSlack * kU * kU * terms * cond * cond; }
  bool has(const std::string& name) const { return in.count(name) != 0; }
  // Row padding of matrix input `name`: 0 when the case has none, else pad + 1 + the input's
  // index, so that no two operands share a row stride (a kernel reading one operand with
  // another's stride fails).
  int64_t in_pad(const std::string& name) const {
    auto it = in.find(name);
    return pad && it != in.end() ? pad + 1 + std::distance(in.begin(), it) : 0;
  }
  const HostTensor& t(const std::string& name) const {
    auto it = in.find(name);
    if (it == in.end()) throw std::logic_error("op table case '" + label + "' has no input " + name);
    return it->second;
  }
  std::string str(const std::string& key, const std::string& def = "") const {
    auto it = attrs.find(key);
    return it == attrs.end() ? def : it->second;
  }
  double num(const std::string& key, double def = 0) const {
    auto it = attrs.find(key);
    return it == attrs.end() ? def : std::stod(it->second);
  }
  int integer(const std::string& key, int def = 0) const { return static_cast<int>(num(key, def)); }
  bool flag(const std::string& key) const { return num(key, 0) != 0; }
};

// Thrown by a backend's entry when the CPU or device running the test lacks what the row needs (a device feature,
// an ISA): the row is reported once and skipped on that backend.
struct Unsupported : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct CpuEnv;  // test_op_table.cpp
struct VkEnv;

// An accuracy miss of a backend's kernel, reported when its cases fail instead of failing the
// test (the tolerance is not changed): cases whose label starts with case_prefix.
struct KnownIssue {
  std::string backend, case_prefix, why;
};

// One row of the table: one op (or one variant of it), its cases and one entry per backend.
struct OpRow {
  std::string op;       // the run-op registry name; for a Vulkan-only op its ops.h name
  std::string variant;  // "" for the op's main row
  std::function<std::vector<OpCase>()> cases;
  std::function<void(CpuEnv&)> cpu;  // kernels/kernels.h call, or empty
  std::function<void(VkEnv&)> vk;    // kernels/vulkan/ops.h call, or empty
  bool both_reductions = false;      // Vulkan: run with subgroup and with shared-memory reductions
  std::vector<KnownIssue> known = {};  // accuracy misses reported instead of failing
  std::string name() const { return variant.empty() ? op : op + " (" + variant + ")"; }
};

// ---- data --------------------------------------------------------------------------------------

inline HostTensor randn(ktest::Rng& g, std::vector<int64_t> shape, float sd = 1.f, float mean = 0.f,
                        bool matrix = true) {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  HostTensor t{std::move(shape), g.normals(static_cast<size_t>(n), sd), matrix};
  for (auto& x : t.v) x += mean;
  return t;
}
inline HostTensor randv(ktest::Rng& g, int64_t n, float sd = 1.f, float mean = 0.f) {
  return randn(g, {n}, sd, mean, false);
}
inline Expected expect(std::vector<int64_t> shape, std::vector<double> v) {
  return Expected{std::move(shape), std::move(v)};
}
inline std::vector<double> apply_each(const std::vector<double>& x, double (*f)(double)) {
  std::vector<double> y(x.size());
  for (size_t i = 0; i < x.size(); ++i) y[i] = f(x[i]);
  return y;
}

// ---- float64 references (docs/MODEL.md) --------------------------------------------------------

inline double gelu_ref(double x) {
  return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (x + 0.044715 * x * x * x)));
}
inline double silu_ref(double x) { return x / (1.0 + std::exp(-x)); }

inline double apply_epilogue(double v, cpu::Epilogue ep) {
  return ep == cpu::Epilogue::Gelu ? gelu_ref(v) : ep == cpu::Epilogue::Silu ? silu_ref(v) : v;
}

// y[M, N] = x[M, K] w[N, K]^T (+ b[N]).
inline std::vector<double> matmul(const std::vector<double>& x, const std::vector<double>& w,
                                  const std::vector<double>* b, int64_t M, int64_t K, int64_t N) {
  std::vector<double> y(static_cast<size_t>(M * N));
  for (int64_t i = 0; i < M; ++i)
    for (int64_t j = 0; j < N; ++j) {
      double s = b ? (*b)[j] : 0.0;
      const double* xr = &x[i * K];
      const double* wr = &w[j * K];
      for (int64_t k = 0; k < K; ++k) s += xr[k] * wr[k];
      y[i * N + j] = s;
    }
  return y;
}

// q [Tq, H*hd], k/v [Tk, KV*hd] dense; rows without a visible key are zeros.
inline std::vector<double> attention_ref(const std::vector<double>& q, const std::vector<double>& k,
                                         const std::vector<double>& v, int64_t Tq, int64_t Tk,
                                         const cpu::AttentionShape& s) {
  const int64_t hd = s.head_dim, qw = int64_t{s.heads} * hd, kw = int64_t{s.kv_heads} * hd;
  const double scale = s.scale != 0 ? s.scale : 1.0 / std::sqrt(double(hd));
  const int group = s.heads / s.kv_heads;
  std::vector<double> out(static_cast<size_t>(Tq * qw), 0.0), p(static_cast<size_t>(std::max<int64_t>(Tk, 1)));
  for (int h = 0; h < s.heads; ++h) {
    const int64_t qo = h * hd, ko = (h / group) * hd;
    for (int64_t i = 0; i < Tq; ++i) {
      const int64_t last = s.causal ? std::min(Tk - 1, i + (Tk - Tq)) : Tk - 1;
      if (last < 0) continue;
      double mx = -INFINITY;
      for (int64_t j = 0; j <= last; ++j) {
        double d = 0;
        for (int64_t c = 0; c < hd; ++c) d += q[i * qw + qo + c] * k[j * kw + ko + c];
        p[j] = d * scale;
        mx = std::max(mx, p[j]);
      }
      double sum = 0;
      for (int64_t j = 0; j <= last; ++j) sum += (p[j] = std::exp(p[j] - mx));
      for (int64_t j = 0; j <= last; ++j)
        for (int64_t c = 0; c < hd; ++c) out[i * qw + qo + c] += p[j] / sum * v[j * kw + ko + c];
    }
  }
  return out;
}

enum class Norm { Rms, Layer, AdaLn };
// Row norms of x [R, C]: rms (p1 = w), layer (p1 = w, p2 = b, each optional), adaLN
// (p1 = shift, p2 = scale).
inline std::vector<double> norm_ref(Norm kind, const std::vector<double>& x, int64_t R, int64_t C,
                                    const std::vector<double>* p1, const std::vector<double>* p2,
                                    double eps) {
  std::vector<double> y(x.size());
  for (int64_t r = 0; r < R; ++r) {
    const double* xr = &x[r * C];
    double mean = 0, ms = 0;
    for (int64_t c = 0; c < C; ++c) mean += xr[c];
    mean = kind == Norm::Rms ? 0.0 : mean / C;
    for (int64_t c = 0; c < C; ++c) ms += (xr[c] - mean) * (xr[c] - mean);
    const double inv = 1.0 / std::sqrt(ms / C + eps);
    for (int64_t c = 0; c < C; ++c) {
      double t = (xr[c] - mean) * inv;
      if (kind == Norm::AdaLn) {
        t = t * (1.0 + (*p2)[c]) + (*p1)[c];
      } else {
        if (p1) t *= (*p1)[c];
        if (p2) t += (*p2)[c];
      }
      y[r * C + c] = t;
    }
  }
  return y;
}

// Rotate-half RoPE of x [T, heads*hd]; row r at position pos0 + r.
inline std::vector<double> rope_ref(std::vector<double> x, int64_t T, int heads, int hd, double theta,
                                    int pos0) {
  const int64_t C = int64_t{heads} * hd;
  for (int64_t r = 0; r < T; ++r)
    for (int h = 0; h < heads; ++h)
      for (int j = 0; j < hd / 2; ++j) {
        const double a = double(pos0 + r) * std::pow(theta, -2.0 * j / hd);
        double& x1 = x[r * C + h * hd + j];
        double& x2 = x[r * C + h * hd + j + hd / 2];
        const double n1 = x1 * std::cos(a) - x2 * std::sin(a), n2 = x2 * std::cos(a) + x1 * std::sin(a);
        x1 = n1;
        x2 = n2;
      }
  return x;
}

inline std::vector<double> timestep_ref(double t, int dim) {
  std::vector<double> out(static_cast<size_t>(dim));
  const int half = dim / 2;
  for (int j = 0; j < half; ++j) {
    const double f = std::exp(-std::log(10000.0) * j / half);
    out[j] = std::cos(t * f);
    out[half + j] = std::sin(t * f);
  }
  return out;
}

// Image [H, W, 3] (values 0..255) -> patches [Np, P*P*3] in (dy, dx, c) order of p/127.5 - 1.
inline std::vector<double> patches_ref(const std::vector<double>& img, int H, int W, int P) {
  const int gw = W / P, L = P * P * 3;
  std::vector<double> out(static_cast<size_t>((H / P) * gw) * L);
  for (int py = 0; py < H / P; ++py)
    for (int px = 0; px < gw; ++px)
      for (int dy = 0; dy < P; ++dy)
        for (int dx = 0; dx < P; ++dx)
          for (int c = 0; c < 3; ++c)
            out[size_t(py * gw + px) * L + (dy * P + dx) * 3 + c] =
                img[(size_t(py * P + dy) * W + px * P + dx) * 3 + c] / 127.5 - 1.0;
  return out;
}

// The centred Gram Xc Xc^T [T, T] of x [T, D] (columns centred over the rows).
inline std::vector<double> gram_ref(std::vector<double> x, int64_t T, int64_t D) {
  for (int64_t c = 0; c < D; ++c) {
    double m = 0;
    for (int64_t r = 0; r < T; ++r) m += x[r * D + c];
    m /= T;
    for (int64_t r = 0; r < T; ++r) x[r * D + c] -= m;
  }
  return matmul(x, x, nullptr, T, D, T);
}
inline double frob_dot(const std::vector<double>& a, const std::vector<double>& b) {
  double s = 0;
  for (size_t i = 0; i < a.size(); ++i) s += a[i] * b[i];
  return s;
}
// <A, B>_F / (||A||_F ||B||_F), 0 when either is zero (a constant side).
inline double cka_ref(const std::vector<double>& a, const std::vector<double>& b) {
  const double na = std::sqrt(frob_dot(a, a)), nb = std::sqrt(frob_dot(b, b));
  return na > 0 && nb > 0 ? frob_dot(a, b) / (na * nb) : 0.0;
}

}  // namespace evla::optable
