// Shared helpers of the compute shaders (included with GL_GOOGLE_include_directive).
#ifndef EVLA_COMMON_GLSL
#define EVLA_COMMON_GLSL

const float kSqrt2OverPi = 0.7978845608028654;
const float kTwoPi = 6.283185307179586;

// 0.5 v (1 + tanh(u)) written as v / (1 + exp(-2u)): the tanh form cancels for v < -2. The
// exponent is capped below float overflow (exp of a larger value is undefined in GLSL).
float gelu_tanh(float v) {
  float u = kSqrt2OverPi * (v + 0.044715 * v * v * v);
  return v / (1.0 + exp(min(-2.0 * u, 80.0)));
}
float silu(float v) { return v / (1.0 + exp(-v)); }

// sin/cos are only accurate near [-pi, pi] on many GPUs: reduce the argument first.
float reduce_angle(float a) { return a - kTwoPi * round(a / kTwoPi); }

#endif
