// The recorded-episode reader (sim/episode_reader.h): what write_episode writes reads back
// exactly, and every malformed file is rejected with a message naming it.
#include <doctest/doctest.h>

#include <fstream>

#include "sim/episode_reader.h"
#include "sim/record.h"
#include "sim/types.h"
#include "tests/test_helpers.h"

using namespace evla;
using namespace evla::sim;

namespace {

EpisodeResult synthetic_episode(int T, int S, int K) {
  EpisodeResult r;
  r.task = "stack";
  r.variant = "visual_matching";
  r.seed = 42;
  r.success = true;
  for (int t = 0; t < T; ++t) {
    StepRecord s;
    s.time_s = 0.8 * t;
    for (int i = 0; i < kStateDim; ++i) s.state.push_back(0.01f * t + i);
    for (int i = 0; i < K * kActionDim; ++i) s.chunk.push_back(-0.5f + 0.001f * (i + 100 * t));
    s.action.assign(s.chunk.begin(), s.chunk.begin() + kActionDim);
    for (int i = 0; i < S * S * 3; ++i) s.image.push_back(uint8_t((i * 7 + t) & 255));
    r.steps.push_back(s);
  }
  return r;
}

std::string message_of(const std::string& dir) {
  try {
    read_episode(dir);
  } catch (const SimError& e) {
    return e.what();
  }
  return "";
}

void overwrite(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f << bytes;
}

}  // namespace

TEST_CASE("episode reader: reads back what write_episode wrote") {
  test::TempDir dir("episode");
  const EpisodeResult r = synthetic_episode(5, 16, 16);
  RecordInfo info;
  info.instruction = "stack the red cube on the blue cube";
  info.image_size = 16;
  info.horizon = 16;
  write_episode(dir.str(), r, info, true);
  const RecordedEpisode e = read_episode(dir.str());
  CHECK(e.task == "stack");
  CHECK(e.instruction == info.instruction);
  CHECK(e.seed == 42);
  CHECK(e.success);
  REQUIRE(e.records == 5);
  CHECK(e.image_size == 16);
  for (size_t t = 0; t < 5; ++t) {
    CHECK(std::equal(r.steps[t].state.begin(), r.steps[t].state.end(), e.state_at(t)));
    CHECK(std::equal(r.steps[t].chunk.begin(), r.steps[t].chunk.end(), e.chunk_at(t)));
    CHECK(std::equal(r.steps[t].image.begin(), r.steps[t].image.end(), e.image(t)));
    CHECK(e.time_s[t] == r.steps[t].time_s);
  }
  CHECK(e.wrist.empty());
}

TEST_CASE("episode reader: malformed recordings are rejected naming the file") {
  test::TempDir dir("episode-bad");
  RecordInfo info;
  info.image_size = 8;
  info.horizon = 4;
  auto fresh = [&] { write_episode(dir.str(), synthetic_episode(3, 8, 4), info, true); };

  fresh();
  std::filesystem::remove(dir.str("chunks.npy"));
  CHECK(message_of(dir.str()).find("chunks.npy: missing") != std::string::npos);

  fresh();
  {  // truncate the state array by 4 bytes
    std::ifstream f(dir.str("state.npy"), std::ios::binary);
    std::string b((std::istreambuf_iterator<char>(f)), {});
    overwrite(dir.str("state.npy"), b.substr(0, b.size() - 4));
  }
  const std::string trunc = message_of(dir.str());
  CHECK(trunc.find("state.npy") != std::string::npos);
  CHECK(trunc.find("truncated") != std::string::npos);

  fresh();  // chunks written for another horizon than episode.json states
  write_npy(dir.str("chunks.npy"), "<f4", {3, 5, 7}, std::vector<float>(3 * 5 * 7).data(), 3 * 5 * 7 * 4);
  const std::string shape = message_of(dir.str());
  CHECK(shape.find("chunks.npy") != std::string::npos);
  CHECK(shape.find("[3, 5, 7], expected [3, 4, 7]") != std::string::npos);

  fresh();
  write_npy(dir.str("time.npy"), "<f4", {3}, std::vector<float>(3).data(), 12);
  CHECK(message_of(dir.str()).find("time.npy: dtype <f4, expected <f8") != std::string::npos);

  fresh();
  overwrite(dir.str("episode.json"), "{\"task\": \"stack\"");
  CHECK(message_of(dir.str()).find("episode.json: not a JSON object") != std::string::npos);

  fresh();
  overwrite(dir.str("actions.npy"), std::string("\x93NUMPY\x01\x00\xff\xff{'descr'", 18));
  CHECK(message_of(dir.str()).find("actions.npy: NPY header length") != std::string::npos);

  CHECK(message_of(dir.str("nope")).find("not a folder") != std::string::npos);
}
