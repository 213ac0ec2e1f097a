#include "serve/openpi_protocol.h"

#include <chrono>
#include <nlohmann/json.hpp>

#include "serve/msgpack_numpy.h"

#ifndef EVLA_VERSION
#define EVLA_VERSION "unknown"
#endif

namespace evla::serve {

nlohmann::json openpi_metadata(const Session& s, const MsgLimits& limits) {
  const ModelConfig& c = s.policy().model().config();
  const Mapping& m = s.mapping();
  return nlohmann::json{{"server", "evla serve"},
                        {"version", EVLA_VERSION},
                        {"protocol", "openpi"},
                        {"model", c.name},
                        {"horizon", c.head.horizon},
                        {"action_dim", c.head.action_dim},
                        {"state_dim", c.head.state_dim},
                        {"control_hz", m.control_hz},
                        {"action_names", m.action_names},
                        {"action_units", m.action_units},
                        {"image", {{"height", c.image.height}, {"width", c.image.width}, {"cameras", c.image.cameras}}},
                        {"scheduler", s.scheduler_name()},
                        {"seed", s.options().seed},
                        {"mapping", mapping_to_json(m)},
                        {"max_message_bytes", limits.max_bytes}};
}

std::span<const char> OpenpiExchange::metadata(const Session& session, const MsgLimits& limits) {
  out_.clear();
  Packer pk(out_);
  pack_json(pk, openpi_metadata(session, limits));
  return {out_.data(), out_.size()};
}

std::span<const char> OpenpiExchange::respond(Session& session, std::span<const uint8_t> request,
                                              const MsgLimits& limits, double prev_total_ms) {
  const auto t0 = std::chrono::steady_clock::now();
  doc_.parse(request, limits);
  const StepInfo& info = session.step(doc_);
  server_ms_ = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();

  const ActionChunk& chunk = session.chunk();
  out_.clear();
  Packer pk(out_);
  pk.pack_map(4);
  pack_str(pk, session.mapping().actions);
  const int64_t shape[2] = {chunk.horizon, chunk.action_dim};
  pack_f32_array(pk, chunk.data.data(), shape);
  pack_str(pk, "server_timing");
  pk.pack_map(prev_total_ms >= 0 ? 2 : 1);
  pack_str(pk, "infer_ms");
  pk.pack_double(server_ms_);
  if (prev_total_ms >= 0) {
    pack_str(pk, "prev_total_ms");
    pk.pack_double(prev_total_ms);
  }
  pack_str(pk, "policy_timing");
  pk.pack_map(1);
  pack_str(pk, "infer_ms");
  pk.pack_double(info.step_ms);
  pack_str(pk, "evla");
  pk.pack_map(6);
  pack_str(pk, "backbone_level");
  pk.pack_int(info.backbone_level);
  pack_str(pk, "head_level");
  pk.pack_int(info.head_level);
  pack_str(pk, "flops");
  pk.pack_double(info.flops);
  pack_str(pk, "full_flops");
  pk.pack_double(info.full_flops);
  pack_str(pk, "episode_step");
  pk.pack_int(info.episode_step);
  pack_str(pk, "reset");
  pack_str(pk, reset_reason_name(info.reset));
  return {out_.data(), out_.size()};
}

}  // namespace evla::serve
