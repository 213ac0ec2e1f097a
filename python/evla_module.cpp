// `import evla`: the runtime's policy (with the ElegantVLA scheduler) and the simulator from
// Python, NumPy arrays in and out (docs/PYTHON.md, "import evla").
//   policy = evla.Policy.load("models/tiny-gr00t-wrist", scheduler="learned:...", ...)
//   out = policy.step([front, wrist], state, "open the drawer")   # uint8 HxWx3, float32 (D,)
//   out["actions"] (horizon, action_dim) float32, out["backbone_level"], out["flops"], ...
//   env = evla.SimEnv("open_drawer"); obs, info = env.reset(seed=0); env.step(action)
// Images are read in place when they are C-contiguous uint8 (no copy); the chunk is returned in a
// new array, so that a later step never changes an array the caller holds.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cmath>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "core/error.h"
#include "runtime/policy.h"
#include "scheduler/factory.h"
#include "scheduler/ladder_spec.h"
#include "scheduler/scheduled_policy.h"
#include "sim/tasks.h"

namespace py = pybind11;

namespace {

using u8_array = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;
using f32_array = py::array_t<float, py::array::c_style | py::array::forcecast>;

class PyPolicy {
 public:
  PyPolicy(const std::string& dir, const std::string& scheduler, int threads, const evla::sched::LadderSpec& ladder,
           int execute_actions, int episode_steps, uint64_t seed)
      : seed_(seed), episode_steps_(episode_steps) {
    if (episode_steps < 1) throw evla::Error("episode_steps must be >= 1, not " + std::to_string(episode_steps));
    evla::PolicyOptions po;
    po.threads = threads;
    policy_ = evla::Policy::load(dir, po);
    if (!scheduler.empty() && scheduler != "none") {
      scheduler_ = evla::sched::make_scheduling_policy(scheduler);
      scheduled_ = std::make_unique<evla::sched::ScheduledPolicy>(*policy_, *scheduler_,
                                                                   ladder.options(execute_actions));
    }
    chunk_ = policy_->make_chunk();
    const evla::ModelConfig& c = policy_->model().config();
    views_.resize(c.image.cameras);
    reset(std::nullopt);
  }

  void reset(std::optional<uint64_t> seed) {
    if (seed) seed_ = *seed;
    if (scheduled_) scheduled_->reset(seed_, episode_steps_);
    else policy_->reset(seed_);
  }

  py::dict step(const std::vector<u8_array>& images, const f32_array& state, const std::string& instruction) {
    const evla::ModelConfig& c = policy_->model().config();
    if (static_cast<int>(images.size()) != c.image.cameras)
      throw evla::Error("images: the model has " + std::to_string(c.image.cameras) + " camera(s), got " +
                        std::to_string(images.size()) + " image(s)");
    for (size_t i = 0; i < images.size(); ++i) {
      const auto& im = images[i];
      if (im.ndim() != 3 || im.shape(2) != 3)
        throw evla::Error("images[" + std::to_string(i) + "]: expected an HxWx3 uint8 array");
      views_[i] = evla::ImageView{im.data(), static_cast<int>(im.shape(0)), static_cast<int>(im.shape(1))};
    }
    if (state.ndim() != 1)
      throw evla::Error("state: expected a 1-D float32 array of " + std::to_string(c.head.state_dim) + " values");
    const evla::Observation obs{views_, std::span<const float>(state.data(), size_t(state.shape(0))), instruction};
    int lb = 0, lh = 0;
    double flops = 0;
    {
      py::gil_scoped_release unlocked;  // the step runs on the runtime's threads
      if (scheduled_) {
        scheduled_->step(obs, chunk_);
        const auto& r = scheduled_->record();
        lb = r.decision.backbone;
        lh = r.decision.head;
        flops = r.flops;
      } else {
        policy_->step(obs, chunk_);
        for (const auto& s : policy_->model().last_stats()) flops += s.flops;
      }
    }
    f32_array actions(std::vector<py::ssize_t>{chunk_.horizon, chunk_.action_dim});
    std::copy(chunk_.data.begin(), chunk_.data.end(), actions.mutable_data());
    py::dict out;
    out["actions"] = actions;
    out["backbone_level"] = lb;
    out["head_level"] = lh;
    out["flops"] = flops;
    out["full_flops"] = policy_->model().full_step_flops();
    return out;
  }

  const evla::ModelConfig& config() const { return policy_->model().config(); }
  std::string scheduler_name() const { return scheduler_ ? scheduler_->name() : "none"; }

 private:
  std::unique_ptr<evla::Policy> policy_;
  std::unique_ptr<evla::sched::SchedulingPolicy> scheduler_;
  std::unique_ptr<evla::sched::ScheduledPolicy> scheduled_;
  evla::ActionChunk chunk_;
  std::vector<evla::ImageView> views_;
  uint64_t seed_;
  int episode_steps_;
};

// The simulator in the Gymnasium Env style: reset(seed) -> (obs, info), step(action) ->
// (obs, reward, terminated, truncated, info); one control tick (0.1 s) per step; reward 1 on the
// tick the task is solved.
class PySimEnv {
 public:
  PySimEnv(const std::string& task, const std::string& variant, int image_size, bool wrist) {
    evla::sim::EnvConfig ec;
    ec.task = evla::sim::parse_task(task);
    ec.variant = evla::sim::parse_variant(variant);
    ec.image_size = image_size;
    ec.wrist_camera = wrist;
    env_ = std::make_unique<evla::sim::Env>(ec);
    obs_ = env_->make_observation();
  }

  py::tuple reset(std::optional<uint64_t> seed) {
    if (seed) seed_ = *seed;
    env_->reset(seed_);
    ticks_ = 0;
    return py::make_tuple(observe(), info());
  }

  py::tuple step(const f32_array& action) {
    if (action.ndim() != 1 || action.shape(0) != evla::sim::kActionDim)
      throw evla::Error("action: expected " + std::to_string(evla::sim::kActionDim) + " float32 values");
    for (py::ssize_t i = 0; i < action.shape(0); ++i)
      if (!std::isfinite(action.data()[i])) throw evla::Error("action[" + std::to_string(i) + "] is not finite");
    env_->set_action(action.data());
    for (int s = 0; s < evla::sim::kStepsPerTick; ++s) env_->step_physics();
    ++ticks_;
    const bool solved = env_->success();
    const bool truncated = !solved && ticks_ >= env_->step_limit();
    return py::make_tuple(observe(), solved ? 1.0 : 0.0, solved, truncated, info());
  }

  int step_limit() const { return env_->step_limit(); }
  std::string instruction() const { return evla::sim::task_instruction(env_->config().task); }

 private:
  py::dict observe() {
    env_->observe(obs_);
    py::list images;
    for (const auto& im : obs_.images) {
      u8_array a(std::vector<py::ssize_t>{obs_.height, obs_.width, 3});
      std::copy(im.begin(), im.end(), a.mutable_data());
      images.append(a);
    }
    f32_array state(static_cast<py::ssize_t>(obs_.state.size()));
    std::copy(obs_.state.begin(), obs_.state.end(), state.mutable_data());
    py::dict d;
    d["images"] = images;
    d["state"] = state;
    d["instruction"] = obs_.instruction;
    return d;
  }
  py::dict info() const {
    py::dict d;
    d["tick"] = ticks_;
    d["time_s"] = env_->time();
    d["success"] = env_->success();
    return d;
  }

  std::unique_ptr<evla::sim::Env> env_;
  evla::sim::SimObservation obs_;
  uint64_t seed_ = 0;
  int ticks_ = 0;
};

}  // namespace

PYBIND11_MODULE(evla, m) {
  m.doc() = "ElegantVLA runtime: the policy with its scheduler, and the simulated arm";
  py::register_exception<evla::Error>(m, "Error", PyExc_ValueError);
  py::register_exception<evla::sim::SimError>(m, "SimError", PyExc_ValueError);
  py::class_<PyPolicy>(m, "Policy")
      .def_static(
          "load",
          [](const std::string& dir, const std::string& scheduler, int threads, const std::string& probe,
             const std::string& level1, const std::string& head_reuse, int max_reuse, int execute_actions,
             int episode_steps, uint64_t seed) {
            evla::sched::LadderSpec ls{probe, level1, head_reuse, max_reuse};
            return std::make_unique<PyPolicy>(dir, scheduler, threads, ls, execute_actions, episode_steps, seed);
          },
          py::arg("dir"), py::arg("scheduler") = "", py::arg("threads") = 1, py::arg("probe") = "probe-first",
          py::arg("level1") = "residual", py::arg("head_reuse") = "fixed", py::arg("max_reuse") = 0,
          py::arg("execute_actions") = 8, py::arg("episode_steps") = 120, py::arg("seed") = 0,
          "Loads a model folder; scheduler: an evla --scheduler spec, or '' for plain full compute")
      .def("step", &PyPolicy::step, py::arg("images"), py::arg("state"), py::arg("instruction"),
           "One control step: a list of HxWx3 uint8 images (one per camera), the float32 state, the instruction")
      .def("reset", &PyPolicy::reset, py::arg("seed") = py::none(), "A new episode (fresh caches; the noise from seed)")
      .def_property_readonly("horizon", [](const PyPolicy& p) { return p.config().head.horizon; })
      .def_property_readonly("action_dim", [](const PyPolicy& p) { return p.config().head.action_dim; })
      .def_property_readonly("state_dim", [](const PyPolicy& p) { return p.config().head.state_dim; })
      .def_property_readonly("cameras", [](const PyPolicy& p) { return p.config().image.cameras; })
      .def_property_readonly("image_size", [](const PyPolicy& p) { return p.config().image.height; })
      .def_property_readonly("scheduler", &PyPolicy::scheduler_name);
  py::class_<PySimEnv>(m, "SimEnv")
      .def(py::init<const std::string&, const std::string&, int, bool>(), py::arg("task"),
           py::arg("variant") = "visual_matching", py::arg("image_size") = 64, py::arg("wrist") = true)
      .def("reset", &PySimEnv::reset, py::arg("seed") = py::none())
      .def("step", &PySimEnv::step, py::arg("action"))
      .def_property_readonly("step_limit", &PySimEnv::step_limit)
      .def_property_readonly("instruction", &PySimEnv::instruction);
}
