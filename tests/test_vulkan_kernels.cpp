// Vulkan kernel checks that are not one op against a reference (those are rows of the op table,
// tests/test_op_table.cpp): a DiT block recorded once as one command buffer and resubmitted,
// arguments the kernels reject (and that they reject what the CPU kernels reject), the F32 <-> F16
// conversion. Validation layer on; guard regions around the block's output.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "core/f16.h"
#include "core/thread_pool.h"
#include "kernels/kernels.h"
#include "kernels/vulkan/ops.h"
#include "tests/op_table.h"
#include "tests/vulkan_testing.h"

using namespace evla::vk;
using namespace evla::vk::testing;
using evla::f16_to_f32;
using evla::f32_to_f16;
using evla::cpu::AttentionShape;
using evla::cpu::Epilogue;
namespace ot = evla::optable;

namespace {
std::vector<double> to_d(const std::vector<float>& v) { return std::vector<double>(v.begin(), v.end()); }
}  // namespace

// The shape of a whole model step: a flow_dit DiT block (adaLN, fused qkv, self-attention, gated
// residuals, GELU MLP) recorded ONCE into one command buffer and submitted twice (X is updated
// in place, so the second submit applies the block again). docs/MODEL.md, action head flow_dit.
EVLA_VK_TEST("vulkan: a DiT block recorded once as one command buffer, submitted twice") {
  Scope s;
  const int S = 17, D = 128, H = 4, hd = 32, MLP = 256;
  const float eps = 1e-6f;
  int seed = 900;
  auto X0 = random_vec(size_t(S) * D, seed++);
  auto c = random_vec(D, seed++);
  auto Wada = random_vec(size_t(6) * D * D, seed++, -0.1f, 0.1f), bada = random_vec(6 * D, seed++, -0.1f, 0.1f);
  auto Wqkv = random_vec(size_t(3) * D * D, seed++, -0.15f, 0.15f), bqkv = random_vec(3 * D, seed++, -0.1f, 0.1f);
  auto Wo = random_vec(size_t(D) * D, seed++, -0.1f, 0.1f), bo = random_vec(D, seed++, -0.1f, 0.1f);
  auto W1 = random_vec(size_t(MLP) * D, seed++, -0.1f, 0.1f), b1 = random_vec(MLP, seed++, -0.1f, 0.1f);
  auto W2 = random_vec(size_t(D) * MLP, seed++, -0.1f, 0.1f), b2 = random_vec(D, seed++, -0.1f, 0.1f);

  // Float64 reference (docs/MODEL.md), from the op table's references.
  AttentionShape sh;
  sh.heads = H; sh.kv_heads = H; sh.head_dim = hd;
  const auto dWada = to_d(Wada), dbada = to_d(bada), dWqkv = to_d(Wqkv), dbqkv = to_d(bqkv), dWo = to_d(Wo),
             dbo = to_d(bo), dW1 = to_d(W1), db1 = to_d(b1), dW2 = to_d(W2), db2 = to_d(b2);
  std::vector<double> sc(D);
  for (int i = 0; i < D; ++i) sc[i] = ot::silu_ref(c[i]);
  const auto ada_ref = ot::matmul(sc, dWada, &dbada, 1, D, 6 * D);
  auto part_ref = [&](int k) { return std::vector<double>(ada_ref.begin() + k * D, ada_ref.begin() + (k + 1) * D); };
  const auto sh1 = part_ref(0), sc1 = part_ref(1), g1 = part_ref(2), sh2 = part_ref(3), sc2 = part_ref(4),
             g2 = part_ref(5);
  auto ref_block = [&](std::vector<double> X) {
    auto n1 = ot::norm_ref(ot::Norm::AdaLn, X, S, D, &sh1, &sc1, eps);
    auto qkv = ot::matmul(n1, dWqkv, &dbqkv, S, D, 3 * D);
    std::vector<double> q(size_t(S) * D), k(q.size()), v(q.size());
    for (int t = 0; t < S; ++t)
      for (int i = 0; i < D; ++i) {
        q[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + i];
        k[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + D + i];
        v[size_t(t) * D + i] = qkv[size_t(t) * 3 * D + 2 * D + i];
      }
    auto o = ot::matmul(ot::attention_ref(q, k, v, S, S, sh), dWo, &dbo, S, D, D);
    for (size_t i = 0; i < X.size(); ++i) X[i] += g1[i % D] * o[i];
    auto n2 = ot::norm_ref(ot::Norm::AdaLn, X, S, D, &sh2, &sc2, eps);
    auto h = ot::apply_each(ot::matmul(n2, dW1, &db1, S, D, MLP), ot::gelu_ref);
    auto m = ot::matmul(h, dW2, &db2, S, MLP, D);
    for (size_t i = 0; i < X.size(); ++i) X[i] += g2[i % D] * m[i];
    return X;
  };
  const auto ref1 = ref_block(to_d(X0));
  const auto ref2 = ref_block(ref1);

  // Load: weights and every activation buffer allocated up front.
  Context& ctx = s.ctx;
  Mat wada = upload_mat(ctx, Wada, 6 * D, D), wqkv = upload_mat(ctx, Wqkv, 3 * D, D),
      wo = upload_mat(ctx, Wo, D, D), w1 = upload_mat(ctx, W1, MLP, D), w2 = upload_mat(ctx, W2, D, MLP);
  Buffer dbada_ = upload_vec(ctx, bada), dbqkv_ = upload_vec(ctx, bqkv), dbo_ = upload_vec(ctx, bo),
         db1_ = upload_vec(ctx, b1), db2_ = upload_vec(ctx, b2), dc = upload_vec(ctx, c);
  Guarded X = guarded(ctx, S, D, 0, &X0);
  Mat csilu = alloc_mat(ctx, 1, D), ada = alloc_mat(ctx, 1, 6 * D), n = alloc_mat(ctx, S, D),
      qkv = alloc_mat(ctx, S, 3 * D), att = alloc_mat(ctx, S, D), tmp = alloc_mat(ctx, S, D);
  Buffer scratch = ctx.alloc_floats(uint64_t(S) * MLP);
  Buffer zero = upload_vec(ctx, std::vector<float>(D, 0.f));
  auto part = [&](int k) { return ada.buf.sub_floats(uint64_t(k) * D, D); };

  auto cmd = ctx.new_cmd();
  cmd->begin();
  add(*cmd, Mat(dc, 1, D), Mat(zero, 1, D), csilu);  // copy c, then silu in place
  silu(*cmd, csilu);
  linear(*cmd, csilu, wada, dbada_, ada);
  adaln_modulate(*cmd, X.view, part(0), part(1), eps, n);
  linear(*cmd, n, wqkv, dbqkv_, qkv);
  attention(*cmd, qkv.col_slice(0, D), qkv.col_slice(D, D), qkv.col_slice(2 * D, D), att, sh);
  linear(*cmd, att, wo, dbo_, tmp);
  gated_residual(*cmd, X.view, tmp, part(2));
  adaln_modulate(*cmd, X.view, part(3), part(4), eps, n);
  gelu_mlp(*cmd, n, w1, db1_, w2, db2_, tmp, scratch);
  gated_residual(*cmd, X.view, tmp, part(5));
  cmd->end();
  MESSAGE("DiT block: " << cmd->dispatches() << " dispatches, " << cmd->barriers() << " barriers");
  CHECK(cmd->dispatches() == 12);
  CHECK(cmd->barriers() <= cmd->dispatches() - 1);

  const size_t pipelines = ctx.pipeline_count(), sets = ctx.descriptor_set_count();
  ctx.run(*cmd);
  const double e1 = ot::nmse(read_checked(ctx, X), ref1);
  CHECK_MESSAGE(e1 < 1e-9, "first submit: NMSE " << e1);
  ctx.run(*cmd);
  const double e2 = ot::nmse(read_checked(ctx, X), ref2);
  CHECK_MESSAGE(e2 < 1e-9, "second submit: NMSE " << e2);

  // Per-step readback in the same recording: the last row of X copied to a staging buffer
  // allocated at load, read through its mapped pointer after the submit.
  Buffer rb = ctx.staging().alloc(D * 4);
  auto step = ctx.new_cmd();
  step->begin();
  adaln_modulate(*step, X.view, part(0), part(1), eps, n);  // any kernel, then the copy
  step->copy(n.row_slice(S - 1, 1).buf, rb, D * 4);
  step->end();
  ctx.run(*step);
  const std::vector<double> ada_h = to_d(read_buffer(ctx, ada.buf, 6 * D));
  const std::vector<double> dsh1(ada_h.begin(), ada_h.begin() + D), dsc1(ada_h.begin() + D, ada_h.begin() + 2 * D);
  const auto nref = ot::norm_ref(ot::Norm::AdaLn, ref2, S, D, &dsh1, &dsc1, eps);
  const float* host = static_cast<const float*>(ctx.host_ptr(rb));
  REQUIRE(host != nullptr);
  const std::vector<float> last(host, host + D);
  const double e3 = ot::nmse(last, std::vector<double>(nref.end() - D, nref.end()));
  CHECK_MESSAGE(e3 < 1e-9, "readback: NMSE " << e3);
  MESSAGE("DiT block NMSE: first submit " << e1 << ", second " << e2 << ", readback " << e3);
  ctx.staging().reset();
  CHECK(ctx.pipeline_count() == pipelines);
  CHECK(ctx.descriptor_set_count() == sets);
}

TEST_CASE("vulkan: F32 <-> F16 conversion") {
  // Pure host code: runs with or without a device.
  CHECK(f32_to_f16(0.f) == 0);
  CHECK(f32_to_f16(-0.f) == 0x8000);
  CHECK(f32_to_f16(1.f) == 0x3C00);
  CHECK(f32_to_f16(-2.f) == 0xC000);
  CHECK(f32_to_f16(65504.f) == 0x7BFF);
  CHECK(f32_to_f16(1e6f) == 0x7C00);             // overflow -> inf
  CHECK(f32_to_f16(5.9604645e-8f) == 0x0001);    // smallest subnormal
  CHECK(f32_to_f16(1.f + 1.f / 2048) == 0x3C00);  // halfway: ties to even
  CHECK(f32_to_f16(1.f + 3.f / 2048) == 0x3C02);
  CHECK(std::isnan(f16_to_f32(f32_to_f16(NAN))));
  int mismatches = 0;  // every finite half survives the round trip
  for (uint32_t h = 0; h < 0x7C00; ++h) mismatches += f32_to_f16(f16_to_f32(uint16_t(h))) != h;
  CHECK(mismatches == 0);
  auto v = random_vec(1000, 5, -100, 100);
  double worst = 0;
  for (float x : v) worst = std::max(worst, double(std::abs(f16_to_f32(f32_to_f16(x)) - x) / std::abs(x)));
  CHECK(worst <= 1.0 / 2048);
}

EVLA_VK_TEST("vulkan: F16 weights on a device without 16-bit storage give MissingFeature") {
  Scope s;
  if (s.ctx.device().storage_16bit) {
    MESSAGE("the device has 16-bit storage: nothing to check");
    return;
  }
  // The per-op rule: a clear MissingFeature, the caller keeps F32 weights.
  auto w = random_vec(64, 1);
  Mat wd = upload_f16(s.ctx, w.data(), 8, 8);
  Mat x = alloc_mat(s.ctx, 2, 8), y = alloc_mat(s.ctx, 2, 8);
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  try {
    linear(*cmd, x, wd, Buffer{}, y);
    FAIL("no error for F16 weights without 16-bit storage");
  } catch (const VulkanError& e) {
    CHECK(e.kind() == ErrorKind::MissingFeature);
  }
  cmd->end();
}

EVLA_VK_TEST("vulkan: linear rejects an activation epilogue with accumulate, as cpu::linear does") {
  Scope s;
  // The CPU kernel's message.
  evla::ThreadPool pool(1);
  std::vector<float> xh(2 * 8, 0.5f), wh(4 * 8, 0.25f), yh(2 * 4, 0.f);
  evla::Tensor xt(xh.data(), {2, 8}), wt(wh.data(), {4, 8}), yt(yh.data(), {2, 4});
  std::string cpu_msg;
  try {
    evla::cpu::linear(pool, xt, wt, nullptr, yt, Epilogue::Gelu, true);
  } catch (const evla::Error& e) {
    cpu_msg = e.what();
  }
  REQUIRE(!cpu_msg.empty());
  // Vulkan: the same message (after the "vulkan: " prefix) for each activation, with or without
  // a bias; accumulate without an activation, and an activation without accumulate, record.
  Mat x = alloc_mat(s.ctx, 2, 8), w = alloc_mat(s.ctx, 4, 8), y = alloc_mat(s.ctx, 2, 4);
  Buffer b = s.ctx.alloc_floats(4);
  auto cmd = s.ctx.new_cmd();
  cmd->begin();
  for (Epilogue ep : {Epilogue::Gelu, Epilogue::Silu})
    for (bool bias : {false, true}) {
      CAPTURE(int(ep));
      CAPTURE(bias);
      try {
        linear(*cmd, x, w, bias ? b : Buffer{}, y, ep, true);
        FAIL("no error for an activation epilogue with accumulate");
      } catch (const VulkanError& e) {
        CHECK(e.kind() == ErrorKind::Runtime);
        CHECK(std::string(e.what()) == "vulkan: " + cpu_msg);
      }
    }
  CHECK_NOTHROW(linear(*cmd, x, w, b, y, Epilogue::None, true));
  CHECK_NOTHROW(linear(*cmd, x, w, b, y, Epilogue::Gelu, false));
  cmd->end();
}

EVLA_VK_TEST("vulkan: a slice of an F16 view at a byte offset that is not a multiple of 4 says why") {
  Scope s;
  // [12, 5] F16: row r starts 10 r bytes in, column c 2 c bytes in.
  std::vector<float> w(12 * 5, 1.f);
  Mat m = upload_f16(s.ctx, w.data(), 12, 5);
  CHECK_NOTHROW(m.row_slice(2, 3));  // byte 20
  CHECK_NOTHROW(m.col_slice(2, 3));  // byte 4
  CHECK_THROWS_WITH_AS(m.row_slice(3, 6),
                       "vulkan: Mat::row_slice: row 3 of an F16 view [12, 5] with row stride 5 is at element 15 = "
                       "byte offset 30; a slice must start at a byte offset that is a multiple of 4 (for F16: an "
                       "even element offset)",
                       VulkanError);
  CHECK_THROWS_WITH_AS(m.col_slice(1, 2),
                       "vulkan: Mat::col_slice: column 1 of an F16 view [12, 5] with row stride 5 is at element 1 = "
                       "byte offset 2; a slice must start at a byte offset that is a multiple of 4 (for F16: an "
                       "even element offset)",
                       VulkanError);
  // A slice of a slice counts from the view it is taken of.
  CHECK_THROWS_WITH_AS(m.row_slice(2, 8).row_slice(1, 2), doctest::Contains("byte offset 10;"), VulkanError);
  // Buffer::sub names the offset and the rule.
  CHECK_THROWS_WITH_AS(m.buf.sub(6), doctest::Contains("offset 6 B is not a multiple of 4"), VulkanError);
  CHECK_THROWS_WITH_AS(m.buf.sub(8, m.buf.size), doctest::Contains("outside a"), VulkanError);
}

EVLA_VK_TEST("vulkan: copy rejects different widths and a source that is neither dst's rows nor one row") {
  Scope s;
  Mat a = alloc_mat(s.ctx, 4, 6), b = alloc_mat(s.ctx, 3, 6);
  auto cmd = s.ctx.new_cmd();
  CHECK_THROWS_WITH_AS(copy(*cmd, a.col_slice(0, 5), a), doctest::Contains("widths differ"), evla::Error);
  CHECK_THROWS_WITH_AS(copy(*cmd, a, b), doctest::Contains("one row"), evla::Error);
}
