// Tests of the named-op dispatch behind `evla run-op` (kernels/cpu/op_registry.h): every op runs
// from tensors read back from a .safetensors file and gives the same numbers as calling the
// kernel directly; outputs survive a write/read round trip; bad names and attributes are errors
// that name the culprit.
#include <cstdio>
#include <filesystem>
#include <set>

#include "kernels/cpu/op_registry.h"
#include "core/error.h"
#include "runtime/safetensors.h"
#include "tests/test_kernels_common.h"

using namespace evla;
using namespace evla::ktest;

namespace {

NamedTensor rand_tensor(Rng& rng, const std::string& name, std::vector<int64_t> shape,
                        float sd = 1.f) {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  return NamedTensor{name, std::move(shape), rng.normals(static_cast<size_t>(n), sd)};
}

struct OpCase {
  std::string op;
  std::vector<NamedTensor> in;
  cpu::OpAttrs attrs;
};

std::string tmp_path(const std::string& tag) {
  return (std::filesystem::temp_directory_path() /
          ("evla_run_op_" + tag + "_" + std::to_string(::getpid()) + ".safetensors"))
      .string();
}

// Writes the inputs to a file, reads them back, runs the op, round-trips the outputs.
cpu::OpOutputs run_through_files(const OpCase& c, ThreadPool& pool) {
  const std::string in_path = tmp_path("in_" + c.op), out_path = tmp_path("out_" + c.op);
  write_safetensors(in_path, c.in);
  cpu::OpOutputs out;
  {
    SafeTensors st = SafeTensors::open(in_path);
    cpu::OpInputs inputs;
    for (const auto& n : st.names()) inputs[n] = st.get(n);
    out = cpu::run_named_op(c.op, inputs, c.attrs, pool);
  }
  std::vector<NamedTensor> w;
  for (const auto& [n, t] : out) w.push_back(NamedTensor{n, t.shape, t.data});
  write_safetensors(out_path, w);
  cpu::OpOutputs back;
  {
    SafeTensors st = SafeTensors::open(out_path);
    for (const auto& n : st.names()) {
      const Tensor t = st.get(n);
      back[n] = cpu::OpTensor{std::vector<int64_t>(t.shape, t.shape + t.ndim),
                              std::vector<float>(t.data, t.data + t.numel())};
    }
  }
  std::remove(in_path.c_str());
  std::remove(out_path.c_str());
  REQUIRE(back.size() == out.size());
  for (const auto& [n, t] : out) {
    REQUIRE(back.count(n));
    CHECK(back[n].shape == t.shape);
    CHECK(back[n].data == t.data);
  }
  return back;
}

const NamedTensor& find(const OpCase& c, const std::string& n) {
  for (const auto& t : c.in)
    if (t.name == n) return t;
  FAIL("no input " << n);
  return c.in[0];
}
Tensor tv(const NamedTensor& t) {
  Tensor x(const_cast<float*>(t.data.data()), {t.shape[0], t.shape.size() > 1 ? t.shape[1] : 1});
  if (t.shape.size() == 1) x = Tensor(const_cast<float*>(t.data.data()), {1, t.shape[0]});
  return x;
}

}  // namespace

TEST_CASE("kernels: run-op covers every op through a safetensors round trip") {
  Rng rng(41);
  ThreadPool pool(2);
  std::vector<float> img(16 * 8 * 3);
  for (auto& p : img) p = static_cast<float>(rng.pick(0, 255));
  std::vector<OpCase> cases = {
      {"linear", {rand_tensor(rng, "x", {5, 12}), rand_tensor(rng, "w", {9, 12}), rand_tensor(rng, "b", {9})},
       {{"epilogue", "gelu"}}},
      {"attention", {rand_tensor(rng, "qkv", {11, 4 * 16 + 2 * 2 * 16})},
       {{"heads", "4"}, {"kv_heads", "2"}, {"causal", "1"}}},
      {"rmsnorm", {rand_tensor(rng, "x", {3, 10}), rand_tensor(rng, "w", {10})}, {{"eps", "1e-5"}}},
      {"layernorm", {rand_tensor(rng, "x", {3, 10}), rand_tensor(rng, "w", {10}), rand_tensor(rng, "b", {10})}, {}},
      {"adaln_modulate", {rand_tensor(rng, "x", {3, 10}), rand_tensor(rng, "shift", {10}), rand_tensor(rng, "scale", {10})}, {}},
      {"rope", {rand_tensor(rng, "x", {6, 2 * 8})}, {{"heads", "2"}, {"pos0", "3"}}},
      {"gelu_tanh", {rand_tensor(rng, "x", {4, 5})}, {}},
      {"silu", {rand_tensor(rng, "x", {20})}, {}},
      {"swiglu_mlp", {rand_tensor(rng, "x", {3, 8}), rand_tensor(rng, "w_gate", {16, 8}), rand_tensor(rng, "w_up", {16, 8}),
                      rand_tensor(rng, "w_down", {8, 16}), rand_tensor(rng, "y", {3, 8})}, {{"accumulate", "1"}}},
      {"gelu_mlp", {rand_tensor(rng, "x", {3, 8}), rand_tensor(rng, "w1", {16, 8}), rand_tensor(rng, "b1", {16}),
                    rand_tensor(rng, "w2", {8, 16}), rand_tensor(rng, "b2", {8})}, {}},
      {"gated_residual", {rand_tensor(rng, "x", {3, 8}), rand_tensor(rng, "y", {3, 8}), rand_tensor(rng, "gate", {8})}, {}},
      {"add", {rand_tensor(rng, "a", {16, 7}), rand_tensor(rng, "b", {16, 7})}, {}},
      {"patch_embed", {NamedTensor{"image", {16, 8, 3}, img}, rand_tensor(rng, "w", {6, 4 * 4 * 3}),
                       rand_tensor(rng, "b", {6}), rand_tensor(rng, "pos", {8, 6})}, {{"patch", "4"}}},
      {"timestep_embedding", {}, {{"t", "250"}, {"dim", "16"}}},
      {"euler_step", {rand_tensor(rng, "x", {16, 7}), rand_tensor(rng, "v", {16, 7})}, {{"dt", "0.25"}}},
      {"ddim_step", {rand_tensor(rng, "x", {16, 7}), rand_tensor(rng, "eps", {16, 7})},
       {{"alpha_bar", "0.3"}, {"alpha_bar_prev", "0.6"}, {"clip", "1"}}},
      {"linear_cka", {rand_tensor(rng, "x", {9, 20}), rand_tensor(rng, "y", {9, 20})}, {}},
      {"centred_gram", {rand_tensor(rng, "x", {9, 20})}, {}},
  };
  std::set<std::string> covered;
  for (const auto& c : cases) {
    INFO("op " << c.op);
    auto out = run_through_files(c, pool);
    covered.insert(c.op);
    for (const auto& [n, t] : out)
      for (float v : t.data) CHECK(std::isfinite(v));
    // Same numbers as a direct kernel call, for a representative subset.
    if (c.op == "linear") {
      const auto& x = find(c, "x"); const auto& w = find(c, "w"); const auto& b = find(c, "b");
      std::vector<float> y(5 * 9);
      Tensor yt(y.data(), {5, 9});
      cpu::linear(pool, tv(x), tv(w), b.data.data(), yt, cpu::Epilogue::Gelu);
      CHECK(out["out"].data == y);
      CHECK(out["out"].shape == std::vector<int64_t>{5, 9});
    } else if (c.op == "attention") {
      const auto& f = find(c, "qkv");
      Tensor qkv = tv(f);
      std::vector<float> o(11 * 64);
      Tensor ot(o.data(), {11, 64});
      cpu::AttentionShape s;
      s.heads = 4; s.kv_heads = 2; s.head_dim = 16; s.causal = true;
      cpu::attention(pool, qkv.col_slice(0, 64), qkv.col_slice(64, 32), qkv.col_slice(96, 32), ot, s);
      CHECK(out["out"].data == o);
    } else if (c.op == "patch_embed") {
      std::vector<uint8_t> px(img.begin(), img.end());
      std::vector<float> o(8 * 6), scratch(8 * 48);
      Tensor ot(o.data(), {8, 6});
      cpu::patch_embed(pool, px.data(), 16, 8, 4, tv(find(c, "w")), find(c, "b").data.data(),
                       tv(find(c, "pos")), ot, scratch.data());
      CHECK(out["out"].data == o);
    } else if (c.op == "timestep_embedding") {
      std::vector<float> te(16);
      cpu::timestep_embedding(250.f, 16, te.data());
      CHECK(out["out"].data == te);
    } else if (c.op == "linear_cka") {
      std::vector<float> sc(static_cast<size_t>(cpu::linear_cka_scratch(9, 20)));
      const double v = cpu::linear_cka(pool, tv(find(c, "x")), tv(find(c, "y")), sc.data());
      CHECK(out["cka"].data[0] == static_cast<float>(v));
    } else if (c.op == "centred_gram") {
      // Feed the gram back as an anchor: CKA of x with itself is 1.
      cpu::OpInputs in;
      NamedTensor x = find(c, "x");
      in["x"] = tv(x);
      in["anchor_gram"] = Tensor(out["gram"].data.data(), {9, 9});
      in["anchor_norm"] = Tensor(out["norm"].data.data(), {1});
      auto r = cpu::run_named_op("cka_with_anchor", in, {}, pool);
      covered.insert("cka_with_anchor");
      CHECK(r["cka"].data[0] == doctest::Approx(1.0).epsilon(1e-5));
    }
  }
  for (const auto& n : cpu::op_names()) {
    INFO("op " << n << " not exercised");
    CHECK(covered.count(n));
  }
}

TEST_CASE("kernels: run-op errors name the op, tensor or attribute") {
  ThreadPool pool(1);
  std::vector<float> x(12, 1.f), w(4, 1.f);
  cpu::OpInputs in{{"x", Tensor(x.data(), {3, 4})}, {"w", Tensor(w.data(), {4})}};
  auto msg = [&](const std::string& op, const cpu::OpInputs& i, const cpu::OpAttrs& a) {
    try {
      cpu::run_named_op(op, i, a, pool);
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  CHECK(msg("nosuch", in, {}).find("unknown op 'nosuch'") != std::string::npos);
  CHECK(msg("rmsnorm", in, {{"epz", "1"}}).find("unknown attribute 'epz'") != std::string::npos);
  CHECK(msg("rmsnorm", in, {{"eps", "abc"}}).find("'eps'") != std::string::npos);
  CHECK(msg("rmsnorm", {{"x", in["x"]}}, {}).find("missing input tensor 'w'") != std::string::npos);
  cpu::OpInputs extra = in;
  extra["bias"] = in["w"];
  CHECK(msg("rmsnorm", extra, {}).find("unknown input tensor 'bias'") != std::string::npos);
  std::vector<float> w5(5, 1.f);
  CHECK(msg("rmsnorm", {{"x", in["x"]}, {"w", Tensor(w5.data(), {5})}}, {}).find("'w'") != std::string::npos);
  CHECK(msg("attention", {{"q", in["x"]}, {"k", in["x"]}, {"v", in["x"]}}, {}).find("'heads'") != std::string::npos);
  CHECK(msg("linear", {{"x", in["x"]}, {"w", in["x"]}}, {{"epilogue", "relu"}}).find("epilogue") != std::string::npos);
}
