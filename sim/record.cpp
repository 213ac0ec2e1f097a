// Deterministic float math on every x86/ARM machine: no fused multiply-add contraction in this file.
#pragma GCC optimize("fp-contract=off")
#include "sim/record.h"

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <nlohmann/json.hpp>

#define STB_IMAGE_WRITE_IMPLEMENTATION
#include <stb_image_write.h>

#include "core/output_file.h"

namespace evla::sim {

namespace fs = std::filesystem;

void ensure_writable_dir(const std::string& dir) {
  if (dir.empty()) throw SimError("output folder is empty");
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) throw SimError("cannot create output folder '" + dir + "': " + ec.message());
  if (!fs::is_directory(dir, ec)) throw SimError("output path '" + dir + "' is not a folder");
  std::string probe = (fs::path(dir) / ".evla_write_test").string();
  std::FILE* f = std::fopen(probe.c_str(), "wb");
  if (!f) throw SimError("output folder '" + dir + "' is not writable: " + std::strerror(errno));
  std::fclose(f);
  fs::remove(probe, ec);
}

void write_npy(const std::string& path, const std::string& descr, const std::vector<size_t>& shape, const void* data,
               size_t bytes) {
  std::string sh = "(";
  for (size_t i = 0; i < shape.size(); ++i) sh += std::to_string(shape[i]) + (shape.size() == 1 || i + 1 < shape.size() ? ", " : "");
  sh += ")";
  std::string header = "{'descr': '" + descr + "', 'fortran_order': False, 'shape': " + sh + ", }";
  size_t total = 10 + header.size() + 1;
  size_t pad = (64 - total % 64) % 64;
  header += std::string(pad, ' ') + "\n";
  std::FILE* f = std::fopen(path.c_str(), "wb");
  if (!f) throw SimError("cannot write '" + path + "': " + std::strerror(errno));
  const char magic[8] = {'\x93', 'N', 'U', 'M', 'P', 'Y', 1, 0};
  uint16_t hl = uint16_t(header.size());
  unsigned char hlb[2] = {uint8_t(hl & 0xff), uint8_t(hl >> 8)};
  bool ok = std::fwrite(magic, 1, 8, f) == 8 && std::fwrite(hlb, 1, 2, f) == 2 &&
            std::fwrite(header.data(), 1, header.size(), f) == header.size() &&
            (bytes == 0 || std::fwrite(data, 1, bytes, f) == bytes);
  ok = (std::fclose(f) == 0) && ok;
  if (!ok) throw SimError("short write to '" + path + "'");
}

void write_png(const std::string& path, int w, int h, const uint8_t* rgb) {
  if (!stbi_write_png(path.c_str(), w, h, 3, rgb, w * 3)) throw SimError("cannot write PNG '" + path + "'");
}

void write_contact_sheet(const std::string& path, const std::vector<const uint8_t*>& frames, int w, int h, int cols) {
  if (frames.empty()) return;
  cols = std::max(1, std::min(cols, int(frames.size())));
  int rows = int((frames.size() + cols - 1) / cols);
  const int gap = 2;
  int W = cols * w + (cols - 1) * gap, H = rows * h + (rows - 1) * gap;
  std::vector<uint8_t> img(size_t(W) * H * 3, 0);
  for (size_t i = 0; i < frames.size(); ++i) {
    if (!frames[i]) continue;
    int cx = int(i % cols) * (w + gap), cy = int(i / cols) * (h + gap);
    for (int y = 0; y < h; ++y)
      std::memcpy(&img[(size_t(cy + y) * W + cx) * 3], frames[i] + size_t(y) * w * 3, size_t(w) * 3);
  }
  write_png(path, W, H, img.data());
}

std::string episode_json(const EpisodeResult& r, const RecordInfo& info) {
  nlohmann::json j;
  j["task"] = r.task;
  j["variant"] = r.variant;
  j["seed"] = r.seed;
  j["instruction"] = info.instruction;
  j["success"] = r.success;
  j["steps"] = r.ticks;
  j["calls"] = r.calls;
  j["sim_time_s"] = r.sim_time_s;
  j["total_flops"] = r.total_flops;
  j["latency_mean_s"] = r.latency_mean_s;
  j["latency_p50_s"] = r.latency_p50_s;
  j["latency_p95_s"] = r.latency_p95_s;
  j["latency_max_s"] = r.latency_max_s;
  j["wall_mean_s"] = r.wall_mean_s;
  j["control_hz"] = r.control_hz;
  j["image_size"] = info.image_size;
  j["horizon"] = info.horizon;
  j["execute_actions"] = info.execute_actions;
  if (info.action_noise_m > 0) j["action_noise_m"] = info.action_noise_m;
  if (!info.labels.empty()) j["labels"] = info.labels;
  if (info.label_every_tick) j["label_every_tick"] = true;
  j["latency_mode"] = info.latency;
  j["device_profile"] = info.profile;
  j["control_dt_s"] = kControlDt;
  j["physics_dt_s"] = kPhysicsDt;
  j["records"] = r.steps.size();
  if (info.perturbation) {
    const Perturbation& p = *info.perturbation;
    nlohmann::json q;
    q["kind"] = perturbation_kind_name(p.kind);
    q["phase"] = perturbation_phase_name(p.phase);
    q["applied"] = p.applied;
    q["tick"] = p.tick;
    q["time_s"] = p.time_s;
    q["subject"] = p.subject;
    q["displacement_m"] = {p.displacement.x, p.displacement.y, p.displacement.z};
    q["trigger_distance_m"] = p.trigger_distance;
    if (p.kind == PerturbationKind::BeltSpeed) {
      q["belt_speed_before"] = p.belt_speed_before;
      q["belt_speed_after"] = p.belt_speed_after;
    }
    j["perturbation"] = q;
  }
  return j.dump(2);
}

void write_episode(const std::string& dir, const EpisodeResult& r, const RecordInfo& info, bool npy) {
  ensure_writable_dir(dir);
  {
    std::string p = (fs::path(dir) / "episode.json").string();
    const std::string why = evla::write_whole_file(p, episode_json(r, info) + "\n");
    if (!why.empty()) throw SimError("cannot write '" + p + "': " + why);
  }
  if (!npy) return;
  const size_t T = r.steps.size();
  const size_t S = size_t(info.image_size);
  const size_t K = T ? r.steps[0].chunk.size() / kActionDim : size_t(info.horizon);
  std::vector<uint8_t> img, wrist;
  std::vector<float> st, ac, ch;
  std::vector<double> tm, lat;
  bool have_img = T && !r.steps[0].image.empty(), have_wrist = T && !r.steps[0].wrist.empty();
  for (const auto& s : r.steps) {
    if (have_img) img.insert(img.end(), s.image.begin(), s.image.end());
    if (have_wrist) wrist.insert(wrist.end(), s.wrist.begin(), s.wrist.end());
    st.insert(st.end(), s.state.begin(), s.state.end());
    ac.insert(ac.end(), s.action.begin(), s.action.end());
    ch.insert(ch.end(), s.chunk.begin(), s.chunk.end());
    tm.push_back(s.time_s);
    lat.push_back(s.latency_s);
  }
  auto P = [&](const char* n) { return (fs::path(dir) / n).string(); };
  if (have_img) write_npy(P("images.npy"), "|u1", {T, S, S, 3}, img.data(), img.size());
  if (have_wrist) write_npy(P("wrist.npy"), "|u1", {T, S, S, 3}, wrist.data(), wrist.size());
  write_npy(P("state.npy"), "<f4", {T, size_t(kStateDim)}, st.data(), st.size() * 4);
  write_npy(P("actions.npy"), "<f4", {T, size_t(kActionDim)}, ac.data(), ac.size() * 4);
  write_npy(P("chunks.npy"), "<f4", {T, K, size_t(kActionDim)}, ch.data(), ch.size() * 4);
  write_npy(P("time.npy"), "<f8", {T}, tm.data(), tm.size() * 8);
  write_npy(P("latency.npy"), "<f8", {T}, lat.data(), lat.size() * 8);
}

}  // namespace evla::sim
