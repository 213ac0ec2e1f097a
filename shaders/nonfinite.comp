#version 450
// Counts the non-finite floats (NaN or +-Inf) of a 2-D view [rows, cols] (row stride) in one
// workgroup: out[0] = the count, as a float. By the bits (exponent all ones), so no compiler
// assumption about NaN can drop the test. The scheduler's "NaN or Inf forces a full step" check
// on the device, so that only this scalar is read back.
layout(local_size_x_id = 0, local_size_y = 1, local_size_z = 1) in;
layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) writeonly buffer O { float o[]; };
layout(push_constant) uniform PC { uint rows, cols, x_off, x_stride, o_off; } pc;

const uint NT = gl_WorkGroupSize.x;
shared uint red[NT];

void main() {
  const uint tid = gl_LocalInvocationID.x;
  const uint total = pc.rows * pc.cols;
  uint n = 0u;
  for (uint i = tid; i < total; i += NT) {
    const uint r = i / pc.cols, c = i % pc.cols;
    const uint bits = floatBitsToUint(x[pc.x_off + r * pc.x_stride + c]);
    if ((bits & 0x7f800000u) == 0x7f800000u) ++n;
  }
  red[tid] = n;
  barrier();
  for (uint s = NT / 2u; s > 0u; s >>= 1u) {
    if (tid < s) red[tid] += red[tid + s];
    barrier();
  }
  if (tid == 0u) o[pc.o_off] = float(red[0]);
}
