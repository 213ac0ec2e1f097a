// A scheduler input that says which instruction the robot follows, at no model FLOPs: a fixed
// random code of the instruction's token ids (a bag of words). Each id maps to a pseudo-random
// vector in [-1, 1]^kDims (a hash of the id, the same in every process and build); the code is
// their mean, scaled to unit length. Instructions with the same words get the same code,
// paraphrases sharing words nearby ones. With it a learned scheduler can spend compute where a
// task needs it (stacking a cube on another) and reuse where another task tolerates it, which the
// motion and progress signals alone cannot tell apart.
#pragma once
#include <span>

namespace evla::sched {

constexpr int kInstructionCodeDims = 4;

// out[0..kInstructionCodeDims): the code of `ids`; all zero for no ids.
void instruction_code(std::span<const int> ids, float* out);

}  // namespace evla::sched
