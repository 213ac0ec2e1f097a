// The episode's noise stream of aligned head reuse (docs/SCHEDULER.md, "Head reuse"): when a
// call executes s actions, x^0 moves up by s rows (row r <- row r + s) and its freed tail takes
// the stream's next rows, so row r of x^0 always belongs to the same action of the episode
// however many chunks were taken, as the cached denoising deltas do.
#pragma once
#include <cstdint>
#include <span>
#include <vector>

namespace evla::sched {

class AlignedNoise {
 public:
  // x^0 is horizon x action_dim; the stream's new rows are multiplied by `scale` (the policy's
  // noise_scale). Allocates here only.
  AlignedNoise(int horizon, int action_dim, float scale);

  // Starts the episode `seed` from its first x^0 (Policy::reset's, already scaled); the stream
  // continues at row `horizon`.
  void begin(uint64_t seed, std::span<const float> x0);
  // Moves x^0 up by `rows` rows (>= 0) and fills the tail from the stream. No allocation.
  void advance(int rows);
  std::span<const float> x0() const { return x0_; }

 private:
  int K_, A_;
  float scale_;
  std::vector<float> x0_;
  uint64_t seed_ = 0;
  int64_t next_row_ = 0;  // the stream row that advance appends next
};

}  // namespace evla::sched
