#include "serve/openpi_protocol.h"

#include <chrono>
#include <nlohmann/json.hpp>

#include "serve/msgpack_numpy.h"


namespace evla::serve {

nlohmann::json openpi_metadata(const Session& s, const MsgLimits& limits) {
  nlohmann::json j = s.describe("openpi", limits.max_bytes);
  j["mapping"] = mapping_to_json(s.mapping());
  return j;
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
  const StepInfo& info = session.step(doc_, t0);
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
  pk.pack_map(kStepInfoFields);
  pack_step_info(pk, info);
  return {out_.data(), out_.size()};
}

}  // namespace evla::serve
