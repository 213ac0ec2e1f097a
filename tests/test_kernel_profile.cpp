// kernels/kernel_profile.h: an installed profile records every public kernel call of the
// installing thread (name, shape, FLOPs, times), nested calls inside their caller, nothing when
// none is installed, nothing from other threads, and at most its capacity.
#include <doctest/doctest.h>

#include <thread>

#include "kernels/kernel_profile.h"
#include "test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

TEST_CASE("kernel profile: linear records its name, M x N x K, 2MNK FLOPs and an interval") {
  ThreadPool pool(2);
  Rng rng(1);
  Mat x(5, 24), w(40, 24), y(5, 40);
  x.randn(rng);
  w.randn(rng);
  Tensor xt = x.t(), wt = w.t(), yt = y.t();
  CHECK(KernelProfile::installed() == nullptr);
  cpu::linear(pool, xt, wt, nullptr, yt);  // nothing installed: nothing to record into
  KernelProfile profile(16);
  {
    ScopedKernelProfile installed(&profile);
    CHECK(KernelProfile::installed() == &profile);
    cpu::linear(pool, xt, wt, nullptr, yt);
  }
  CHECK(KernelProfile::installed() == nullptr);
  cpu::linear(pool, xt, wt, nullptr, yt);  // uninstalled again: not recorded
  REQUIRE(profile.events().size() == 1);
  const KernelEvent& e = profile.events()[0];
  CHECK(std::string(e.name) == "linear");
  CHECK(e.dims[0] == 5);
  CHECK(e.dims[1] == 40);
  CHECK(e.dims[2] == 24);
  CHECK(e.dims[3] == -1);
  CHECK(e.flops == doctest::Approx(2.0 * 5 * 40 * 24));
  CHECK(e.begin_ns > 0);
  CHECK(e.end_ns >= e.begin_ns);
}

TEST_CASE("kernel profile: gelu_mlp's two linears nest inside its event, in begin order") {
  ThreadPool pool(1);
  Rng rng(2);
  Mat x(3, 16), w1(32, 16), w2(16, 32), y(3, 16);
  x.randn(rng);
  w1.randn(rng);
  w2.randn(rng);
  std::vector<float> b1(32, 0.f), b2(16, 0.f), scratch(3 * 32);
  Tensor xt = x.t(), w1t = w1.t(), w2t = w2.t(), yt = y.t();
  KernelProfile profile;
  ScopedKernelProfile installed(&profile);
  cpu::gelu_mlp(pool, xt, w1t, b1.data(), w2t, b2.data(), yt, scratch.data());
  const auto ev = profile.events();
  REQUIRE(ev.size() == 3);
  CHECK(std::string(ev[0].name) == "gelu_mlp");
  CHECK(ev[0].flops == doctest::Approx(4.0 * 3 * 16 * 32));
  for (int i = 1; i <= 2; ++i) {
    CHECK(std::string(ev[i].name) == "linear");
    CHECK(ev[i].begin_ns >= ev[0].begin_ns);
    CHECK(ev[i].end_ns <= ev[0].end_ns);
  }
  CHECK(ev[1].dims[1] == 32);  // fc1: N = 32
  CHECK(ev[2].dims[1] == 16);  // fc2: N = 16
  CHECK(ev[2].begin_ns >= ev[1].end_ns);
}

TEST_CASE("kernel profile: a full profile counts the rest as dropped; clear() starts over") {
  std::vector<float> a(64, 1.f), b(64, 2.f), c(64);
  KernelProfile profile(2);
  ScopedKernelProfile installed(&profile);
  for (int i = 0; i < 3; ++i) cpu::add(a.data(), b.data(), c.data(), 64);
  CHECK(profile.events().size() == 2);
  CHECK(profile.dropped() == 1);
  CHECK(c[63] == 3.f);  // the dropped call still ran
  profile.clear();
  CHECK(profile.events().empty());
  CHECK(profile.dropped() == 0);
  cpu::euler_step(c.data(), a.data(), 0.5f, 64);
  REQUIRE(profile.events().size() == 1);
  CHECK(std::string(profile.events()[0].name) == "euler_step");
  CHECK(profile.events()[0].dims[0] == 64);
}

TEST_CASE("kernel profile: other threads' kernels are not recorded; nesting restores the outer profile") {
  std::vector<float> a(32, 1.f), b(32, 1.f), c(32);
  KernelProfile outer, inner;
  ScopedKernelProfile o(&outer);
  {
    ScopedKernelProfile i(&inner);
    cpu::add(a.data(), b.data(), c.data(), 32);
    std::thread t([&] {
      CHECK(KernelProfile::installed() == nullptr);
      cpu::add(a.data(), b.data(), c.data(), 32);
    });
    t.join();
  }
  CHECK(KernelProfile::installed() == &outer);
  cpu::add(a.data(), b.data(), c.data(), 32);
  CHECK(inner.events().size() == 1);
  CHECK(outer.events().size() == 1);
}

TEST_CASE("kernel profile: causal attention counts only the (query, key) pairs it computes") {
  ThreadPool pool(1);
  Rng rng(3);
  const int64_t T = 40;
  cpu::AttentionShape s;
  s.heads = 2;
  s.kv_heads = 1;
  s.head_dim = 16;
  s.causal = true;
  Mat q(T, 32), k(T, 16), v(T, 16), out(T, 32);
  q.randn(rng);
  k.randn(rng);
  v.randn(rng);
  Tensor qt = q.t(), kt = k.t(), vt = v.t(), ot = out.t();
  KernelProfile profile;
  ScopedKernelProfile installed(&profile);
  cpu::attention(pool, qt, kt, vt, ot, s);
  s.causal = false;
  cpu::attention(pool, qt, kt, vt, ot, s);
  REQUIRE(profile.events().size() == 2);
  CHECK(profile.events()[0].flops == doctest::Approx(4.0 * (T * (T + 1) / 2) * 16 * 2));
  CHECK(profile.events()[1].flops == doctest::Approx(4.0 * T * T * 16 * 2));
  CHECK(profile.events()[0].dims[2] == 2);
  CHECK(profile.events()[0].dims[3] == 16);
}
