#include "bench/bench_kernels.h"

#include <benchmark/benchmark.h>
#include <cblas.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <regex>
#include <set>
#include <sstream>

#if defined(__AVX512F__) || defined(__FMA__)
#include <immintrin.h>
#endif
#if defined(__ARM_NEON)
#include <arm_neon.h>
#endif

#include "kernels/cpu/panel_gemm.h"
#include "kernels/kernels.h"
#include "runtime/config.h"
#include "core/error.h"
#include "core/thread_pool.h"

extern "C" void openblas_set_num_threads(int);

namespace evla::bench {


std::string load_average() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  if (!(f >> a >> b >> c)) return "";
  return a + " " + b + " " + c;
}

namespace {

// ---- buffers --------------------------------------------------------------------------------
struct Buf {
  float* p = nullptr;
  int64_t n = 0;
  explicit Buf(int64_t count, uint64_t seed = 1, float scale = 1.f) : n(count) {
    size_t bytes = ((std::max<int64_t>(count, 1) * sizeof(float) + 63) / 64) * 64;
    p = static_cast<float*>(std::aligned_alloc(64, bytes));
    if (!p) throw Error("bench kernels: out of memory");
    uint64_t s = seed * 0x9E3779B97F4A7C15ull + 12345;
    for (int64_t i = 0; i < count; ++i) {
      s = s * 6364136223846793005ull + 1442695040888963407ull;
      p[i] = scale * (static_cast<float>(static_cast<int32_t>(s >> 32)) * (1.f / 2147483648.f));
    }
  }
  ~Buf() { std::free(p); }
  Buf(const Buf&) = delete;
  Buf& operator=(const Buf&) = delete;
  Tensor t(int64_t rows, int64_t cols) const { return Tensor(p, {rows, cols}); }
};

// ---- peaks ----------------------------------------------------------------------------------
constexpr int kFmaChains = 12;

// FLOPs of fma_loop_*(iters).
double fma_loop_flops(int64_t iters, int lanes) { return 2.0 * kFmaChains * lanes * double(iters); }

#if defined(__AVX512F__)
float fma_loop_512(int64_t iters) {
  __m512 a[kFmaChains];
  for (int k = 0; k < kFmaChains; ++k) a[k] = _mm512_set1_ps(1.f + 0.01f * k);
  const __m512 b = _mm512_set1_ps(0.9999f), c = _mm512_set1_ps(1e-4f);
  for (int64_t i = 0; i < iters; ++i)
    for (int k = 0; k < kFmaChains; ++k) a[k] = _mm512_fmadd_ps(a[k], b, c);
  __m512 s = a[0];
  for (int k = 1; k < kFmaChains; ++k) s = _mm512_add_ps(s, a[k]);
  alignas(64) float lanes[16];  // not _mm512_reduce_add_ps: GCC 12 warns inside its header
  _mm512_store_ps(lanes, s);
  float sum = 0.f;
  for (float x : lanes) sum += x;
  return sum;
}
#endif
#if defined(__FMA__)
float fma_loop_256(int64_t iters) {
  __m256 a[kFmaChains];
  for (int k = 0; k < kFmaChains; ++k) a[k] = _mm256_set1_ps(1.f + 0.01f * k);
  const __m256 b = _mm256_set1_ps(0.9999f), c = _mm256_set1_ps(1e-4f);
  for (int64_t i = 0; i < iters; ++i)
    for (int k = 0; k < kFmaChains; ++k) a[k] = _mm256_fmadd_ps(a[k], b, c);
  __m256 s = a[0];
  for (int k = 1; k < kFmaChains; ++k) s = _mm256_add_ps(s, a[k]);
  float o[8];
  _mm256_storeu_ps(o, s);
  return o[0] + o[1] + o[2] + o[3] + o[4] + o[5] + o[6] + o[7];
}
#endif
#if defined(__ARM_NEON) && defined(__aarch64__)
float fma_loop_neon(int64_t iters) {
  float32x4_t a[kFmaChains];
  for (int k = 0; k < kFmaChains; ++k) a[k] = vdupq_n_f32(1.f + 0.01f * k);
  const float32x4_t b = vdupq_n_f32(0.9999f), c = vdupq_n_f32(1e-4f);
  for (int64_t i = 0; i < iters; ++i)
    for (int k = 0; k < kFmaChains; ++k) a[k] = vfmaq_f32(c, a[k], b);
  float32x4_t s = a[0];
  for (int k = 1; k < kFmaChains; ++k) s = vaddq_f32(s, a[k]);
  return vaddvq_f32(s);
}
#endif
[[maybe_unused]] float fma_loop_scalar(int64_t iters) {  // the fallback of widest_fma
  float a[kFmaChains];
  for (int k = 0; k < kFmaChains; ++k) a[k] = 1.f + 0.01f * k;
  for (int64_t i = 0; i < iters; ++i)
    for (int k = 0; k < kFmaChains; ++k) a[k] = std::fma(a[k], 0.9999f, 1e-4f);
  float s = 0;
  for (float v : a) s += v;
  return s;
}

struct FmaImpl {
  const char* name;
  int lanes;
  float (*fn)(int64_t);
};
FmaImpl widest_fma() {
#if defined(__AVX512F__)
  return {"avx512", 16, fma_loop_512};
#elif defined(__FMA__)
  return {"avx2+fma", 8, fma_loop_256};
#elif defined(__ARM_NEON) && defined(__aarch64__)
  return {"neon", 4, fma_loop_neon};
#else
  return {"scalar", 1, fma_loop_scalar};
#endif
}

volatile float g_sink = 0;

// ---- cases ----------------------------------------------------------------------------------
struct Case {
  std::string kernel, variant, shape, bound = "compute";
  std::set<std::string> sources;
  double flops = 0, bytes = 0;
  std::string baseline;  // full name of the baseline case
  bool is_baseline = false;
  // Allocates the buffers and returns the timed call (owning them).
  std::function<std::function<void()>()> setup;
  std::string name() const { return kernel + "/" + variant + "/" + shape; }
};

std::string dims(std::initializer_list<int64_t> d, const char* sep = "x") {
  std::string s;
  for (int64_t v : d) {
    if (!s.empty()) s += sep;  // (a temporary "" + to_string trips GCC 12's -Wrestrict)
    s += std::to_string(v);
  }
  return s;
}

// The bare-sgemm baseline case of an M x N x K linear (its setup is the caller's).
Case sgemm_baseline(const std::string& kernel, int64_t M, int64_t N, int64_t K) {
  Case base;
  base.kernel = kernel;
  base.variant = "openblas";
  base.shape = dims({M, N, K});
  base.is_baseline = true;
  base.flops = 2.0 * M * N * K;
  base.bytes = 4.0 * (M * K + N * K + M * N);
  return base;
}

struct Builder {
  ThreadPool& pool;
  int threads;
  std::vector<Case> cases;
  std::map<std::string, size_t> index;

  // Adds or merges (same name: the source is added).
  Case* add(Case c, const std::string& source) {
    auto it = index.find(c.name());
    if (it != index.end()) {
      if (!source.empty()) cases[it->second].sources.insert(source);
      return nullptr;
    }
    if (!source.empty()) c.sources.insert(source);
    index[c.name()] = cases.size();
    cases.push_back(std::move(c));
    return &cases.back();
  }

  // y[M, N] = x[M, K] W[N, K]^T + b, ours and bare sgemm.
  void linear(int64_t M, int64_t N, int64_t K, const std::string& what, const std::string& src) {
    const std::string shape = dims({M, N, K});
    Case base = sgemm_baseline("sgemm", M, N, K);
    const int th = threads;
    base.setup = [M, N, K, th] {
      auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(N * K, 2, 0.05f),
           y = std::make_shared<Buf>(M * N, 3);
      return std::function<void()>([x, w, y, M, N, K, th] {
        if (th > 1) openblas_set_num_threads(th);
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, int(M), int(N), int(K), 1.f, x->p, int(K),
                    w->p, int(K), 0.f, y->p, int(N));
        if (th > 1) openblas_set_num_threads(1);
      });
    };
    Case c;
    c.kernel = "linear";
    c.variant = "bias";
    c.shape = shape;
    c.flops = base.flops;
    c.bytes = base.bytes + 4.0 * N;
    c.baseline = base.name();
    ThreadPool* p = &pool;
    c.setup = [M, N, K, p] {
      auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(N * K, 2, 0.05f),
           b = std::make_shared<Buf>(N, 4), y = std::make_shared<Buf>(M * N, 3);
      return std::function<void()>([=] {
        Tensor xt = x->t(M, K), wt = w->t(N, K), yt = y->t(M, N);
        cpu::linear(*p, xt, wt, b->p, yt);
      });
    };
    (void)what;
    const Case unpacked = c;
    add(std::move(c), src);
    // The weight as the model loader keeps it when the shape runs at few rows
    // (runtime/packed_weights.h): packed into panels once, outside the timed call.
    if (cpu::panel_packing_pays(M, N, K)) {
      Case pk = unpacked;
      pk.variant = "packed";
      pk.setup = [M, N, K, p] {
        auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(N * K, 2, 0.05f),
             b = std::make_shared<Buf>(N, 4), y = std::make_shared<Buf>(M * N, 3),
             panels = std::make_shared<Buf>(cpu::panel_floats(N, K), 5);  // 64-byte aligned
        cpu::pack_panels(w->p, N, K, panels->p);
        return std::function<void()>([=] {  // owns the buffers, panels included
          Tensor xt = x->t(M, K), wt = w->t(N, K), yt = y->t(M, N);
          cpu::linear(*p, xt, wt, b->p, yt, cpu::Epilogue::None, false, panels->p);
        });
      };
      add(std::move(pk), src);
    }
    add(std::move(base), src);
  }

  // The same y = x W^T with W streaming from DRAM, as a step reads GR00T's DiT weights (17 rows
  // against 1.66 GB per denoising step): >= 256 MiB of weight copies, the next copy at every call.
  // `linear_dram/panels`: packed as the loader keeps them; `linear_dram/in_place`: unpacked (the
  // skinny GEMM); `sgemm_dram/openblas`: bare sgemm, the baseline.
  void linear_dram(int64_t M, int64_t N, int64_t K, const std::string& src) {
    const std::string shape = dims({M, N, K});
    const int64_t per = N * K, copies = std::max<int64_t>(2, ((int64_t{64} << 20) + per - 1) / per);
    Case base = sgemm_baseline("sgemm_dram", M, N, K);
    const int th = threads;
    base.setup = [=] {
      auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(copies * per, 2, 0.05f),
           y = std::make_shared<Buf>(M * N, 3);
      auto next = std::make_shared<int64_t>(0);
      return std::function<void()>([=] {
        const float* wc = w->p + (*next)++ % copies * per;
        if (th > 1) openblas_set_num_threads(th);
        cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, int(M), int(N), int(K), 1.f, x->p, int(K), wc,
                    int(K), 0.f, y->p, int(N));
        if (th > 1) openblas_set_num_threads(1);
      });
    };
    ThreadPool* p = &pool;
    Case c;
    c.kernel = "linear_dram";
    c.variant = "in_place";
    c.shape = shape;
    c.flops = base.flops;
    c.bytes = base.bytes;
    c.baseline = base.name();
    c.setup = [=] {
      auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(copies * per, 2, 0.05f),
           y = std::make_shared<Buf>(M * N, 3);
      auto next = std::make_shared<int64_t>(0);
      return std::function<void()>([=] {
        Tensor xt = x->t(M, K), wt(w->p + (*next)++ % copies * per, {N, K}), yt = y->t(M, N);
        cpu::linear(*p, xt, wt, nullptr, yt);
      });
    };
    if (cpu::panel_gemm_available()) {
      Case pk = c;
      pk.variant = "panels";
      pk.setup = [=] {
        const int64_t pf = cpu::panel_floats(N, K);
        auto x = std::make_shared<Buf>(M * K, 1), w = std::make_shared<Buf>(per, 2, 0.05f),
             y = std::make_shared<Buf>(M * N, 3), panels = std::make_shared<Buf>(copies * pf, 5);
        for (int64_t i = 0; i < copies; ++i) cpu::pack_panels(w->p, N, K, panels->p + i * pf);
        auto next = std::make_shared<int64_t>(0);
        return std::function<void()>([=] {
          Tensor xt = x->t(M, K), wt = w->t(N, K), yt = y->t(M, N);
          cpu::linear(*p, xt, wt, nullptr, yt, cpu::Epilogue::None, false, panels->p + (*next)++ % copies * pf);
        });
      };
      add(std::move(pk), src);
    }
    add(std::move(c), src);
    add(std::move(base), src);
  }

  void attention(const std::string& variant, int64_t Tq, int64_t Tk, int H, int KV, int hd, bool causal,
                 const std::string& src) {
    cpu::AttentionShape s;
    s.heads = H;
    s.kv_heads = KV;
    s.head_dim = hd;
    s.causal = causal;
    double pairs = double(Tq) * double(Tk);
    if (causal) {
      // query i sees keys 0..i + (Tk - Tq)
      pairs = 0;
      for (int64_t i = 0; i < Tq; ++i) pairs += double(std::min<int64_t>(Tk, std::max<int64_t>(0, i + 1 + (Tk - Tq))));
    }
    const std::string shape = "Tq" + std::to_string(Tq) + "_Tk" + std::to_string(Tk) + "_h" + std::to_string(H) +
                              "_kv" + std::to_string(KV) + "_d" + std::to_string(hd);
    Case base;
    base.kernel = "attention";
    base.variant = "naive-" + variant;
    base.shape = shape;
    base.is_baseline = true;
    base.flops = 4.0 * pairs * hd * H;
    base.bytes = 4.0 * (2.0 * Tq * H * hd + 2.0 * Tk * KV * hd);
    ThreadPool* p = &pool;
    (void)threads;
    base.setup = [=] {
      auto q = std::make_shared<Buf>(Tq * H * hd, 5), k = std::make_shared<Buf>(Tk * KV * hd, 6),
           v = std::make_shared<Buf>(Tk * KV * hd, 7), o = std::make_shared<Buf>(Tq * H * hd, 8);
      auto sc = std::make_shared<Buf>(int64_t(H) * Tq * Tk, 9);  // one score matrix per head
      return std::function<void()>([=] {
        const float scale = 1.f / std::sqrt(float(hd));
        const int group = H / KV;
        // The straightforward composition, per head: S = Q K^T (sgemm), scale + mask + row
        // softmax, O = S V (sgemm). Heads split over the pool; OpenBLAS single-threaded.
        p->parallel_for(H, [&](int64_t h0, int64_t h1) {
          for (int64_t h = h0; h < h1; ++h) {
            float* S = sc->p + h * Tq * Tk;
            const int64_t kh = h / group;
            cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, int(Tq), int(Tk), hd, scale, q->p + h * hd,
                        int(H * hd), k->p + kh * hd, int(KV * hd), 0.f, S, int(Tk));
            for (int64_t i = 0; i < Tq; ++i) {
              float* row = S + i * Tk;
              const int64_t nk = causal ? std::min<int64_t>(Tk, std::max<int64_t>(0, i + 1 + (Tk - Tq))) : Tk;
              float mx = -INFINITY;
              for (int64_t j = 0; j < nk; ++j) mx = std::max(mx, row[j]);
              float sum = 0;
              for (int64_t j = 0; j < nk; ++j) { row[j] = std::exp(row[j] - mx); sum += row[j]; }
              const float inv = sum > 0 ? 1.f / sum : 0.f;
              for (int64_t j = 0; j < nk; ++j) row[j] *= inv;
              for (int64_t j = nk; j < Tk; ++j) row[j] = 0.f;
            }
            cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, int(Tq), hd, int(Tk), 1.f, S, int(Tk),
                        v->p + kh * hd, int(KV * hd), 0.f, o->p + h * hd, int(H * hd));
          }
        });
      });
    };
    Case c;
    c.kernel = "attention";
    c.variant = variant;
    c.shape = shape;
    c.flops = base.flops;
    c.bytes = base.bytes;
    c.baseline = base.name();
    c.setup = [=] {
      auto q = std::make_shared<Buf>(Tq * H * hd, 5), k = std::make_shared<Buf>(Tk * KV * hd, 6),
           v = std::make_shared<Buf>(Tk * KV * hd, 7), o = std::make_shared<Buf>(Tq * H * hd, 8);
      return std::function<void()>([=] {
        Tensor qt = q->t(Tq, H * hd), kt = k->t(Tk, KV * hd), vt = v->t(Tk, KV * hd), ot = o->t(Tq, H * hd);
        cpu::attention(*p, qt, kt, vt, ot, s);
      });
    };
    add(std::move(c), src);
    add(std::move(base), src);
  }

  void memory_case(const std::string& kernel, const std::string& variant, const std::string& shape, double bytes,
                   const std::string& src, std::function<std::function<void()>()> setup) {
    Case c;
    c.kernel = kernel;
    c.variant = variant;
    c.shape = shape;
    c.bound = "memory";
    c.bytes = bytes;
    c.setup = std::move(setup);
    add(std::move(c), src);
  }

  void compute_case(const std::string& kernel, const std::string& variant, const std::string& shape, double flops,
                    double bytes, const std::string& src, std::function<std::function<void()>()> setup) {
    Case c;
    c.kernel = kernel;
    c.variant = variant;
    c.shape = shape;
    c.flops = flops;
    c.bytes = bytes;
    c.setup = std::move(setup);
    add(std::move(c), src);
  }
};

// Every kernel at the shapes of one config (docs/MODEL.md): T = vision tokens + 8 words (the
// synthetic observation's instruction), the head's 1 + K tokens.
void add_config_cases(Builder& b, const ModelConfig& c, bool quick) {
  const std::string src = c.name;
  const int64_t Nv = c.vision_tokens(), T = Nv + std::min(c.llm.max_text_tokens, 8);
  const int64_t Dv = c.vision.width, Dl = c.llm.width, Dh = c.head.width, hd = c.llm.head_dim;
  const int64_t Hq = c.llm.heads, Hkv = c.llm.kv_heads, Mv = c.vision.mlp, Ml = c.llm.mlp, Mh = c.head.mlp;
  const int64_t S = 1 + c.head.horizon, P = c.vision.patch;
  ThreadPool* p = &b.pool;
  // Vision encoder.
  b.linear(Nv, Dv, P * P * 3, "vision.patch_embed", src);
  b.linear(Nv, 3 * Dv, Dv, "vision.qkv", src);
  b.linear(Nv, Dv, Dv, "vision.out", src);
  b.linear(Nv, Mv, Dv, "vision.fc1", src);
  b.linear(Nv, Dv, Mv, "vision.fc2", src);
  b.linear(Nv, Dl, Dv, "vision.proj", src);
  // LLM.
  b.linear(T, Hq * hd, Dl, "llm.q", src);
  b.linear(T, Hkv * hd, Dl, "llm.kv", src);
  b.linear(T, Dl, Hq * hd, "llm.o", src);
  b.linear(T, Ml, Dl, "llm.gate_up", src);
  b.linear(T, Dl, Ml, "llm.down", src);
  // Head.
  b.linear(S, Dh, Dh, "head.qkvo", src);
  b.linear(S, Mh, Dh, "head.fc1", src);
  b.linear(S, Dh, Mh, "head.fc2", src);
  b.linear(1, 6 * Dh, Dh, "head.ada", src);
  if (c.head.type == HeadType::FlowDit) b.linear(T, Dh, Dl, "head.cross_kv", src);
  if (quick) return;

  // The head's weights of >= 2 MiB (GR00T's DiT) as a step reads them: from DRAM.
  for (const auto& nk : {std::pair{Dh, Dh}, std::pair{Mh, Dh}, std::pair{Dh, Mh}})
    if (S <= 32 && nk.first * nk.second >= (int64_t{1} << 19)) b.linear_dram(S, nk.first, nk.second, src);

  // MLPs.
  b.compute_case("swiglu_mlp", "llm", dims({T, Dl, Ml}), 6.0 * T * Dl * Ml, 4.0 * (3 * Dl * Ml + 2 * T * Dl), src, [=] {
    auto x = std::make_shared<Buf>(T * Dl, 1), g = std::make_shared<Buf>(Ml * Dl, 2, 0.05f),
         u = std::make_shared<Buf>(Ml * Dl, 3, 0.05f), d = std::make_shared<Buf>(Dl * Ml, 4, 0.05f),
         y = std::make_shared<Buf>(T * Dl, 5), s = std::make_shared<Buf>(2 * T * Ml, 6);
    return std::function<void()>([=] {
      Tensor xt = x->t(T, Dl), gt = g->t(Ml, Dl), ut = u->t(Ml, Dl), dt = d->t(Dl, Ml), yt = y->t(T, Dl);
      cpu::swiglu_mlp(*p, xt, gt, ut, dt, yt, s->p);
    });
  });
  b.compute_case("gelu_mlp", "vision", dims({Nv, Dv, Mv}), 4.0 * Nv * Dv * Mv, 4.0 * (2 * Dv * Mv + 2 * Nv * Dv), src,
                 [=] {
    auto x = std::make_shared<Buf>(Nv * Dv, 1), w1 = std::make_shared<Buf>(Mv * Dv, 2, 0.05f),
         b1 = std::make_shared<Buf>(Mv, 3), w2 = std::make_shared<Buf>(Dv * Mv, 4, 0.05f),
         b2 = std::make_shared<Buf>(Dv, 5), y = std::make_shared<Buf>(Nv * Dv, 6), s = std::make_shared<Buf>(Nv * Mv, 7);
    return std::function<void()>([=] {
      Tensor xt = x->t(Nv, Dv), w1t = w1->t(Mv, Dv), w2t = w2->t(Dv, Mv), yt = y->t(Nv, Dv);
      cpu::gelu_mlp(*p, xt, w1t, b1->p, w2t, b2->p, yt, s->p);
    });
  });
  b.compute_case("gelu_mlp", "head", dims({S, Dh, Mh}), 4.0 * S * Dh * Mh, 4.0 * (2 * Dh * Mh + 2 * S * Dh), src, [=] {
    auto x = std::make_shared<Buf>(S * Dh, 1), w1 = std::make_shared<Buf>(Mh * Dh, 2, 0.05f),
         b1 = std::make_shared<Buf>(Mh, 3), w2 = std::make_shared<Buf>(Dh * Mh, 4, 0.05f),
         b2 = std::make_shared<Buf>(Dh, 5), y = std::make_shared<Buf>(S * Dh, 6), s = std::make_shared<Buf>(S * Mh, 7);
    return std::function<void()>([=] {
      Tensor xt = x->t(S, Dh), w1t = w1->t(Mh, Dh), w2t = w2->t(Dh, Mh), yt = y->t(S, Dh);
      cpu::gelu_mlp(*p, xt, w1t, b1->p, w2t, b2->p, yt, s->p);
    });
  });
  // Norms, RoPE (memory-bound: bytes = read + write of the activation).
  b.memory_case("rmsnorm", "llm", dims({T, Dl}), 4.0 * (2 * T * Dl + Dl), src, [=] {
    auto x = std::make_shared<Buf>(T * Dl, 1), w = std::make_shared<Buf>(Dl, 2), y = std::make_shared<Buf>(T * Dl, 3);
    return std::function<void()>([=] {
      Tensor xt = x->t(T, Dl), yt = y->t(T, Dl);
      cpu::rmsnorm(*p, xt, w->p, 1e-6f, yt);
    });
  });
  b.memory_case("layernorm", "vision", dims({Nv, Dv}), 4.0 * (2 * Nv * Dv + 2 * Dv), src, [=] {
    auto x = std::make_shared<Buf>(Nv * Dv, 1), w = std::make_shared<Buf>(Dv, 2), bb = std::make_shared<Buf>(Dv, 3),
         y = std::make_shared<Buf>(Nv * Dv, 4);
    return std::function<void()>([=] {
      Tensor xt = x->t(Nv, Dv), yt = y->t(Nv, Dv);
      cpu::layernorm(*p, xt, w->p, bb->p, 1e-6f, yt);
    });
  });
  b.memory_case("adaln_modulate", "head", dims({S, Dh}), 4.0 * (2 * S * Dh + 2 * Dh), src, [=] {
    auto x = std::make_shared<Buf>(S * Dh, 1), sh = std::make_shared<Buf>(Dh, 2), scl = std::make_shared<Buf>(Dh, 3),
         y = std::make_shared<Buf>(S * Dh, 4);
    return std::function<void()>([=] {
      Tensor xt = x->t(S, Dh), yt = y->t(S, Dh);
      cpu::adaln_modulate(*p, xt, sh->p, scl->p, 1e-6f, yt);
    });
  });
  b.memory_case("rope", "llm_q", dims({T, Hq * hd}), 4.0 * 2 * T * Hq * hd, src, [=] {
    auto x = std::make_shared<Buf>(T * Hq * hd, 1);
    const float theta = c.llm.rope_theta;
    return std::function<void()>([=] {
      Tensor xt = x->t(T, Hq * hd);
      cpu::rope(*p, xt, int(Hq), int(hd), theta);
    });
  });
  b.memory_case("gelu_tanh", "vision", dims({Nv, Mv}), 4.0 * 2 * Nv * Mv, src, [=] {
    auto x = std::make_shared<Buf>(Nv * Mv, 1, 0.1f);
    return std::function<void()>([=] { cpu::gelu_tanh(x->p, Nv * Mv); });
  });
  // CKA probe (the scheduler's cost per step): the new Gram against the cached anchor.
  b.compute_case("cka", "with_anchor", dims({T, Dl}), 2.0 * T * T * Dl + 2.0 * T * T, 4.0 * (T * Dl + T * T), src, [=] {
    auto x = std::make_shared<Buf>(T * Dl, 1), a = std::make_shared<Buf>(T * Dl, 2),
         g = std::make_shared<Buf>(T * T, 3), s = std::make_shared<Buf>(cpu::cka_with_anchor_scratch(T, Dl) + 16, 4);
    auto norm = std::make_shared<double>(0);
    Tensor at = a->t(T, Dl);
    cpu::centred_gram(*p, at, g->p, norm.get(), s->p);
    return std::function<void()>([=] {
      Tensor xt = x->t(T, Dl);
      g_sink = float(cpu::cka_with_anchor(*p, xt, g->p, *norm, s->p));
    });
  });
  // Denoising updates and the delta apply at the action chunk's size.
  const int64_t KA = int64_t(c.head.horizon) * c.head.action_dim;
  b.memory_case("euler_step", "chunk", std::to_string(KA), 4.0 * 3 * KA, src, [=] {
    auto x = std::make_shared<Buf>(KA, 1), v = std::make_shared<Buf>(KA, 2);
    return std::function<void()>([=] { cpu::euler_step(x->p, v->p, 1e-7f, KA); });
  });
  b.memory_case("ddim_step", "chunk", std::to_string(KA), 4.0 * 3 * KA, src, [=] {
    auto x = std::make_shared<Buf>(KA, 1, 0.1f), e = std::make_shared<Buf>(KA, 2, 0.1f);
    return std::function<void()>([=] { cpu::ddim_step(x->p, e->p, 0.9f, 0.95f, 0.f, KA); });
  });
  b.memory_case("add", "delta_apply", std::to_string(KA), 4.0 * 3 * KA, src, [=] {
    auto a = std::make_shared<Buf>(KA, 1), d = std::make_shared<Buf>(KA, 2), y = std::make_shared<Buf>(KA, 3);
    return std::function<void()>([=] { cpu::add(a->p, d->p, y->p, KA); });
  });
}

// Shapes that do not depend on a config: attention at 64..1024 tokens, large elementwise.
void add_generic_cases(Builder& b, bool quick) {
  const std::vector<int64_t> tokens = quick ? std::vector<int64_t>{64, 128} : std::vector<int64_t>{64, 128, 256, 512, 1024};
  for (int64_t T : tokens) {
    if (quick) {
      b.attention("self", T, T, 4, 4, 32, false, "");
      b.attention("gqa_causal", T, T, 6, 2, 32, true, "");
      continue;
    }
    // ViT self-attention (SigLIP-like: 16 heads of 72 -> use 64-wide heads, 12 of them).
    b.attention("self", T, T, 12, 12, 64, false, "");
    b.attention("causal", T, T, 12, 12, 64, true, "");
    // LLM: Qwen3-1.7B-like GQA (16 query heads, 8 kv heads, head_dim 128), causal.
    b.attention("gqa_causal", T, T, 16, 8, 128, true, "");
    // DiT cross-attention: 1 + 16 action-side queries against T context tokens (GR00T: 32 x 48).
    b.attention("cross", 17, T, 32, 32, 48, false, "");
  }
  if (quick) return;
  // The GR00T-N1.5 shape's own attentions: SigLIP-2 (256 tokens, 16 heads of 72: not a multiple
  // of 16, so not the 512-bit micro-kernel) and the Qwen3 layer (264 tokens, 16/8 heads of 128).
  b.attention("vit_gr00t", 256, 256, 16, 16, 72, false, "gr00t-n1.5-shape");
  b.attention("llm_gr00t", 264, 264, 16, 8, 128, true, "gr00t-n1.5-shape");
  ThreadPool* p = &b.pool;
  const int64_t n = int64_t(1) << 22;
  b.memory_case("add", "large", std::to_string(n), 4.0 * 3 * n, "", [=] {
    auto a = std::make_shared<Buf>(n, 1), d = std::make_shared<Buf>(n, 2), y = std::make_shared<Buf>(n, 3);
    return std::function<void()>([=] { cpu::add(a->p, d->p, y->p, n); });
  });
  (void)p;
}

// Collects the runs instead of printing Google Benchmark's own table.
class Collector : public benchmark::BenchmarkReporter {
 public:
  struct R { double seconds = 0; int64_t iters = 0; std::string error; };
  std::map<std::string, R> runs;
  bool progress = true;
  bool ReportContext(const Context&) override { return true; }
  void ReportRuns(const std::vector<Run>& rs) override {
    for (const Run& r : rs) {
      if (r.run_type != Run::RT_Iteration) continue;
      R x;
      x.iters = r.iterations;
      x.seconds = r.iterations > 0 ? r.real_accumulated_time / double(r.iterations) : 0;
      if (r.error_occurred) x.error = r.error_message;
      std::string name = r.run_name.function_name;
      runs[name] = x;
      if (progress)
        std::fprintf(stderr, "  [bench] %-60s mean %12.3f us  (%lld iterations)\n", name.c_str(), x.seconds * 1e6,
                     static_cast<long long>(x.iters));
    }
  }
};

void run_registered(double min_time, Collector& col) {
  // Google Benchmark reads its settings from argv-style flags.
  std::string mt = "--benchmark_min_time=" + std::to_string(min_time);
  std::string prog = "evla";
  std::vector<char*> argv{prog.data(), mt.data(), nullptr};
  int argc = 2;
  benchmark::Initialize(&argc, argv.data());
  benchmark::RunSpecifiedBenchmarks(&col);
}

}  // namespace

KernelBenchReport run_kernel_bench(const KernelBenchOptions& opt) {
  KernelBenchReport rep;
  rep.threads = std::max(1, opt.threads);
  rep.load_before = load_average();
  cpu::init_blas_single_thread();
  ThreadPool pool(rep.threads);
  Builder b{pool, rep.threads, {}, {}};
  std::vector<std::string> configs = opt.configs;
  for (const auto& path : configs) {
    if (!std::filesystem::exists(path)) {
      rep.notes.push_back("config " + path + " not found: its shapes skipped");
      continue;
    }
    ModelConfig c = load_config(path);
    add_config_cases(b, c, opt.quick);
  }
  add_generic_cases(b, opt.quick);

  std::regex re;
  const bool filtered = !opt.filter.empty();
  if (filtered) {
    try {
      re = std::regex(opt.filter, std::regex::ECMAScript);
    } catch (const std::regex_error& e) {
      throw Error("bench kernels: --filter '" + opt.filter + "': " + e.what());
    }
  }
  // Selection: a case matching the filter, and the baseline of each selected case.
  std::set<std::string> selected;
  for (const Case& c : b.cases) {
    if (c.is_baseline && !opt.baselines) continue;
    if (!filtered || std::regex_search(c.name(), re)) {
      selected.insert(c.name());
      if (!c.baseline.empty() && opt.baselines) selected.insert(c.baseline);
    }
  }

  benchmark::ClearRegisteredBenchmarks();
  const FmaImpl wide = widest_fma();
  rep.isa = wide.name;
  const int64_t fma_iters = opt.quick ? 1 << 16 : 1 << 18;
  const int T = rep.threads;
  // Every case records its best sample (one sample = `batch` calls, at least ~20 us): on a shared
  // machine the best sample is the kernel's own speed, a mean also measures the other processes.
  // Google Benchmark's mean over its iterations is kept as mean_seconds.
  std::map<std::string, double> best;
  auto timed = [&best](const std::string& name, int batch, const std::function<void()>& fn, benchmark::State& st) {
    double b = best.count(name) ? best[name] : 1e30;
    for (auto _ : st) {
      auto t0 = std::chrono::steady_clock::now();
      for (int k = 0; k < batch; ++k) fn();
      b = std::min(b, std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / batch);
    }
    best[name] = b;
  };
  auto fma_fn = [&pool, T, fma_iters](float (*fn)(int64_t)) {
    return std::function<void()>([&pool, T, fma_iters, fn] {
      pool.parallel_for(T, [&](int64_t b0, int64_t e0) {
        float s = 0;
        for (int64_t i = b0; i < e0; ++i) s += fn(fma_iters);
        g_sink = s;
      });
    });
  };
  const std::function<void()> fma_wide = fma_fn(wide.fn);
  benchmark::RegisterBenchmark("peak/fma/wide", [&](benchmark::State& st) { timed("peak/fma/wide", 1, fma_wide, st); })
      ->UseRealTime();
#if defined(__AVX512F__) && defined(__FMA__)
  const std::function<void()> fma_256 = fma_fn(fma_loop_256);
  benchmark::RegisterBenchmark("peak/fma/avx2", [&](benchmark::State& st) { timed("peak/fma/avx2", 1, fma_256, st); })
      ->UseRealTime();
#endif
  const int64_t tn = opt.quick ? int64_t(1) << 20 : int64_t(1) << 24;
  auto ta = std::make_shared<Buf>(tn, 1), tb = std::make_shared<Buf>(tn, 2), tc = std::make_shared<Buf>(tn, 3);
  const std::function<void()> triad = [&] {
    pool.parallel_for(tn, [&](int64_t b0, int64_t e0) {
      float* a = ta->p;
      const float *x = tb->p, *y = tc->p;
      for (int64_t i = b0; i < e0; ++i) a[i] = x[i] + 3.f * y[i];
    }, 1 << 16);
    benchmark::DoNotOptimize(ta->p[tn / 2]);
  };
  benchmark::RegisterBenchmark("peak/triad", [&](benchmark::State& st) { timed("peak/triad", 1, triad, st); })
      ->UseRealTime();
  // The same triad on arrays that stay in L2 (3 x 128 KiB): the reference of the memory-bound
  // kernels whose working set is cache-sized (every activation of the tiny models is).
  const int64_t tn2 = int64_t(1) << 15;
  auto la = std::make_shared<Buf>(tn2, 4), lb = std::make_shared<Buf>(tn2, 5), lc = std::make_shared<Buf>(tn2, 6);
  const std::function<void()> triad_l2 = [&] {
    pool.parallel_for(tn2, [&](int64_t b0, int64_t e0) {
      float* a = la->p;
      const float *x = lb->p, *y = lc->p;
      for (int64_t i = b0; i < e0; ++i) a[i] = x[i] + 3.f * y[i];
    }, 1 << 14);
    benchmark::DoNotOptimize(la->p[tn2 / 2]);
  };
  benchmark::RegisterBenchmark("peak/triad_l2", [&](benchmark::State& st) { timed("peak/triad_l2", 4, triad_l2, st); })
      ->UseRealTime();

  // The benchmarks; the current case's buffers live until the next case starts.
  std::string live_name;
  std::function<void()> live;
  int live_batch = 1;
  std::vector<const Case*> order;
  for (const Case& c : b.cases)
    if (selected.count(c.name())) order.push_back(&c);
  for (const Case* c : order) {
    benchmark::RegisterBenchmark(c->name().c_str(), [c, &live_name, &live, &live_batch, &timed](benchmark::State& st) {
      if (live_name != c->name()) {
        live = nullptr;
        live = c->setup();
        live_name = c->name();
        live();  // warm (first-touch pages, caches)
        auto t0 = std::chrono::steady_clock::now();
        live();
        const double one = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        live_batch = static_cast<int>(std::clamp(20e-6 / std::max(one, 1e-9), 1.0, 10000.0));
      }
      timed(c->name(), live_batch, live, st);
    })->UseRealTime();
  }
  Collector col;
  col.progress = opt.progress;
  run_registered(opt.min_time, col);
  live = nullptr;
  benchmark::ClearRegisteredBenchmarks();

  auto get = [&](const std::string& n) { return best.count(n) && best[n] < 1e29 ? best[n] : 0.0; };
  auto mean_of = [&](const std::string& n) { return col.runs.count(n) ? col.runs[n].seconds : 0.0; };
  const double fma_s = get("peak/fma/wide");
  if (fma_s > 0) rep.fma_gflops = fma_loop_flops(fma_iters, wide.lanes) * T / fma_s / 1e9;
  const double fma2_s = get("peak/fma/avx2");
  if (fma2_s > 0) rep.fma_gflops_avx2 = fma_loop_flops(fma_iters, 8) * T / fma2_s / 1e9;
  const double tri_s = get("peak/triad");
  if (tri_s > 0) rep.triad_gbps = 3.0 * 4.0 * double(tn) / tri_s / 1e9;
  const double tri2_s = get("peak/triad_l2");
  if (tri2_s > 0) rep.triad_l2_gbps = 3.0 * 4.0 * double(tn2) / tri2_s / 1e9;

  for (const Case* c : order) {
    KernelBenchRow r;
    r.kernel = c->kernel;
    r.variant = c->variant;
    r.shape = c->shape;
    for (const auto& s : c->sources) r.source += (r.source.empty() ? "" : ",") + s;
    r.bound = c->bound;
    r.seconds = get(c->name());
    r.mean_seconds = mean_of(c->name());
    r.flops = c->flops;
    r.bytes = c->bytes;
    r.is_baseline = c->is_baseline;
    if (r.seconds > 0) {
      r.gflops = r.flops / r.seconds / 1e9;
      r.gbps = r.bytes / r.seconds / 1e9;
      if (r.bound == "compute" && rep.fma_gflops > 0) {
        r.peak_fraction = r.gflops / rep.fma_gflops;
        r.peak_ref = "fma";
      }
      // Memory-bound: against the L2 triad when the working set fits in ~1 MiB, else DRAM's.
      const bool cached = r.bytes <= double(1 << 20);
      const double bw = cached ? rep.triad_l2_gbps : rep.triad_gbps;
      if (r.bound == "memory" && bw > 0) {
        r.peak_fraction = r.gbps / bw;
        r.peak_ref = cached ? "triad-l2" : "triad-dram";
      }
    }
    r.baseline = c->baseline;
    if (!r.baseline.empty()) {
      r.baseline_seconds = get(r.baseline);
      if (r.baseline_seconds > 0 && r.seconds > 0) r.speed_vs_baseline = r.baseline_seconds / r.seconds;
    }
    rep.rows.push_back(r);
  }
  rep.load_after = load_average();
  return rep;
}

void print_kernel_bench(FILE* out, const KernelBenchReport& r) {
  std::fprintf(out, "evla bench kernels: backend %s%s%s, %s, load average before %s, after %s\n",
               r.backend.c_str(), r.device.empty() ? "" : " on ", r.device.c_str(),
               r.backend == "cpu" ? (std::to_string(r.threads) + " thread(s)").c_str() : "device",
               r.load_before.c_str(), r.load_after.c_str());
  if (r.fma_gflops > 0 || r.triad_gbps > 0) {
    std::fprintf(out, "  measured peaks (this process, %d thread(s)): FMA %.1f GFLOP/s (%s)", r.threads, r.fma_gflops,
                 r.isa.c_str());
    if (r.fma_gflops_avx2 > 0) std::fprintf(out, ", %.1f GFLOP/s with 256-bit FMA", r.fma_gflops_avx2);
    std::fprintf(out, "; STREAM triad %.1f GB/s (DRAM-sized arrays), %.1f GB/s (L2-sized)\n", r.triad_gbps,
                 r.triad_l2_gbps);
  }
  for (const auto& n : r.notes) std::fprintf(out, "  note: %s\n", n.c_str());
  std::fprintf(out, "  %-11s %-14s %-26s %11s %9s %8s %7s  %s\n", "kernel", "variant", "shape", "us/call", "GFLOP/s",
               "GB/s", "%peak", "vs baseline (baseline time / ours)");
  for (const auto& x : r.rows) {
    char ratio[96] = "";
    if (!x.baseline.empty() && x.speed_vs_baseline > 0)
      std::snprintf(ratio, sizeof ratio, "%.3fx vs %s", x.speed_vs_baseline,
                    x.kernel.rfind("linear", 0) == 0 ? "sgemm" : "naive GEMM+softmax+GEMM");
    char gf[16] = "-", gb[16] = "-", pk[16] = "-";
    if (x.flops > 0) std::snprintf(gf, sizeof gf, "%.2f", x.gflops);
    if (x.bytes > 0) std::snprintf(gb, sizeof gb, "%.2f", x.gbps);
    if (x.peak_fraction > 0)
      std::snprintf(pk, sizeof pk, "%.1f%%%s", 100 * x.peak_fraction, x.peak_ref == "triad-l2" ? "L2" : "");
    std::fprintf(out, "  %-11s %-14s %-26s %11.3f %9s %8s %7s  %s%s\n", x.kernel.c_str(), x.variant.c_str(),
                 x.shape.c_str(), x.seconds * 1e6, gf, gb, pk, x.is_baseline ? "(baseline) " : "", ratio);
  }
  std::fprintf(out, "  us/call: best sample (each sample >= ~20 us of calls); %%peak: of the FMA peak for "
                    "compute-bound kernels, of the triad bandwidth for memory-bound ones (L2: working set "
                    "<= 1 MiB, against the L2-sized triad)\n");
}

nlohmann::json kernel_bench_json(const KernelBenchReport& r) {
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& x : r.rows)
    rows.push_back({{"kernel", x.kernel}, {"variant", x.variant}, {"shape", x.shape}, {"source", x.source},
                    {"bound", x.bound}, {"seconds", x.seconds}, {"mean_seconds", x.mean_seconds}, {"flops", x.flops}, {"bytes", x.bytes},
                    {"gflops", x.gflops}, {"gbps", x.gbps}, {"peak_fraction", x.peak_fraction}, {"peak_ref", x.peak_ref},
                    {"is_baseline", x.is_baseline}, {"baseline", x.baseline},
                    {"baseline_seconds", x.baseline_seconds}, {"speed_vs_baseline", x.speed_vs_baseline}});
  return {{"backend", r.backend}, {"device", r.device}, {"isa", r.isa}, {"threads", r.threads},
          {"load_before", r.load_before}, {"load_after", r.load_after},
          {"peak_fma_gflops", r.fma_gflops}, {"peak_fma_gflops_256bit", r.fma_gflops_avx2},
          {"peak_triad_gbps", r.triad_gbps}, {"peak_triad_l2_gbps", r.triad_l2_gbps}, {"notes", r.notes}, {"results", rows}};
}

}  // namespace evla::bench
