// The two MLPs with fused epilogues, and the patch embedding (im2col of a uint8 image followed
// by one linear). All temporaries live in the caller's scratch.
#include <cblas.h>

#include <algorithm>
#include <string>

#include "kernels/cpu/activations_inl.h"
#include "kernels/cpu/panel_gemm.h"
#include "kernels/cpu/parallel_inl.h"
#include "kernels/kernel_profile.h"
#include "kernels/kernels.h"
#include "core/error.h"

namespace evla::cpu {

void swiglu_mlp(ThreadPool& pool, const Tensor& x, const Tensor& w_gate, const Tensor& w_up,
                const Tensor& w_down, Tensor& y, float* scratch, bool accumulate,
                const MlpPanels& panels) {
  const int64_t M = x.rows(), D = x.cols(), F = w_gate.rows();
  KernelScope scope("swiglu_mlp", 6.0 * M * D * F, M, D, F);
  if (w_gate.cols() != D || w_up.rows() != F || w_up.cols() != D || w_down.rows() != y.cols() ||
      w_down.cols() != F || y.rows() != M || w_gate.row_stride() != D || w_up.row_stride() != D)
    throw Error("swiglu_mlp: shape mismatch: x [" + std::to_string(M) + ", " + std::to_string(D) +
                "], gate [" + std::to_string(F) + ", " + std::to_string(w_gate.cols()) +
                "], up [" + std::to_string(w_up.rows()) + ", " + std::to_string(w_up.cols()) +
                "], down [" + std::to_string(w_down.rows()) + ", " +
                std::to_string(w_down.cols()) + "], y [" + std::to_string(y.rows()) + ", " +
                std::to_string(y.cols()) + "]");
  if (M == 0) return;
  float* g = scratch;
  float* u = scratch + M * F;
  const int64_t ldx = x.row_stride();
  // Gate and up GEMMs per tile of hidden features; silu(g) * u fused on the hot tile.
  constexpr int64_t tile = 64;
  static_assert(tile == kPanelWidth, "a thread's tile range must start on a panel");
  const int64_t tiles = (F + tile - 1) / tile;
  const bool tiny = 4.0 * M * F * D < kMinParallelFlops;
  const bool use_panels = panels.first && panels.up;
  auto run = [&](int64_t t0, int64_t t1) {
    const int64_t n0 = t0 * tile, nn = std::min(F, t1 * tile) - n0;
    if (D == 0) {
      for (int64_t r = 0; r < M; ++r) std::fill(g + r * F + n0, g + r * F + n0 + nn, 0.f);
      return;
    }
    if (!(use_panels &&
          panel_gemm(x.data, ldx, panels.first + n0 * D, D, g + n0, F, M, nn, false) &&
          panel_gemm(x.data, ldx, panels.up + n0 * D, D, u + n0, F, M, nn, false))) {
      cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(M),
                  static_cast<int>(nn), static_cast<int>(D), 1.f, x.data, static_cast<int>(ldx),
                  w_gate.data + n0 * D, static_cast<int>(D), 0.f, g + n0, static_cast<int>(F));
      cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, static_cast<int>(M),
                  static_cast<int>(nn), static_cast<int>(D), 1.f, x.data, static_cast<int>(ldx),
                  w_up.data + n0 * D, static_cast<int>(D), 0.f, u + n0, static_cast<int>(F));
    }
    for (int64_t r = 0; r < M; ++r) silu_mul_inplace(g + r * F + n0, u + r * F + n0, nn);
  };
  if (tiny) run(0, tiles);
  else pool.parallel_for(tiles, [&](int64_t t0, int64_t t1) { run(t0, t1); }, 1);
  Tensor h(g, {M, F});
  linear(pool, h, w_down, nullptr, y, Epilogue::None, accumulate, panels.second);
}

void gelu_mlp(ThreadPool& pool, const Tensor& x, const Tensor& w1, const float* b1,
              const Tensor& w2, const float* b2, Tensor& y, float* scratch, bool accumulate,
              const MlpPanels& panels) {
  const int64_t M = x.rows(), F = w1.rows();
  KernelScope scope("gelu_mlp", 4.0 * M * x.cols() * F, M, x.cols(), F);
  if (w2.cols() != F)
    throw Error("gelu_mlp: fc1 has " + std::to_string(F) + " outputs but fc2 takes " +
                std::to_string(w2.cols()));
  Tensor h(scratch, {M, F});
  linear(pool, x, w1, b1, h, Epilogue::Gelu, false, panels.first);
  linear(pool, h, w2, b2, y, Epilogue::None, accumulate, panels.second);
}

void patch_embed(ThreadPool& pool, const uint8_t* image, int height, int width, int patch,
                 const Tensor& w, const float* b, const Tensor& pos, Tensor& out, float* scratch,
                 const float* panels) {
  if (patch <= 0 || height % patch != 0 || width % patch != 0)
    throw Error("patch_embed: image " + std::to_string(height) + "x" + std::to_string(width) +
                " is not divisible by patch " + std::to_string(patch));
  const int gh = height / patch, gw = width / patch;
  const int64_t Np = int64_t{gh} * gw, K = int64_t{patch} * patch * 3;
  if (w.cols() != K || out.rows() != Np || out.cols() != w.rows() || pos.rows() != Np ||
      pos.cols() != w.rows())
    throw Error("patch_embed: shape mismatch: " + std::to_string(Np) + " patches of " +
                std::to_string(K) + " values, w [" + std::to_string(w.rows()) + ", " +
                std::to_string(w.cols()) + "], pos [" + std::to_string(pos.rows()) + ", " +
                std::to_string(pos.cols()) + "], out [" + std::to_string(out.rows()) + ", " +
                std::to_string(out.cols()) + "]");
  const int64_t D = w.rows();
  KernelScope scope("patch_embed", 2.0 * Np * K * D, Np, K, D);
  // im2col + normalisation p/127.5 - 1, and out = pos (the GEMM then accumulates onto it).
  pool.parallel_for(Np, [&](int64_t p0, int64_t p1) {
    for (int64_t p = p0; p < p1; ++p) {
      const int py = static_cast<int>(p / gw), px = static_cast<int>(p % gw);
      float* dst = scratch + p * K;
      for (int dy = 0; dy < patch; ++dy) {
        const uint8_t* src =
            image + (static_cast<int64_t>(py * patch + dy) * width + int64_t{px} * patch) * 3;
        float* d = dst + int64_t{dy} * patch * 3;
        for (int i = 0; i < patch * 3; ++i) d[i] = static_cast<float>(src[i]) / 127.5f - 1.f;
      }
      std::copy(pos.row(p), pos.row(p) + D, out.row(p));
    }
  }, min_rows_for(K + D));
  Tensor patches(scratch, {Np, K});
  linear(pool, patches, w, b, out, Epilogue::None, true, panels);
}

}  // namespace evla::cpu
