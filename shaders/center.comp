#version 450
// Column centring for CKA: y[r, c] = x[r, c] - mean_r x[r, c]; x [T, D] (row stride), y [T, D]
// contiguous. mode 1 writes only the means, y[c] = mean_r x[r, c] (mean pooling of z).
// One thread per column (grid-stride).
layout(local_size_x_id = 0, local_size_y = 1, local_size_z = 1) in;
layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) writeonly buffer Y { float y[]; };
layout(push_constant) uniform PC { uint T, D, x_off, x_stride, y_off, mode; } pc;

void main() {
  for (uint c = gl_GlobalInvocationID.x; c < pc.D; c += gl_NumWorkGroups.x * gl_WorkGroupSize.x) {
    float s = 0.0;
    for (uint r = 0; r < pc.T; ++r) s += x[pc.x_off + r * pc.x_stride + c];
    float mean = s / float(pc.T);
    if (pc.mode == 1u) {
      y[pc.y_off + c] = mean;
      continue;
    }
    for (uint r = 0; r < pc.T; ++r) y[pc.y_off + r * pc.D + c] = x[pc.x_off + r * pc.x_stride + c] - mean;
  }
}
