#version 450
// Elementwise ops over a 2-D [rows, cols] view (row strides; a 1-D op is one row), grid-stride:
//  0 gelu  y = gelu_tanh(a)      1 silu  y = silu(a)       2 add  y = a + b
//  3 mul   y = a * b             4 axpy  y = a + s0 * b (Euler: x += dt v)
//  5 ddim  y = sqrt(s1) x0 + sqrt(1 - s1) b, x0 = (a - sqrt(1 - s0) b) / sqrt(s0), clamp s2
//  6 gated residual y = a + b * c[col]                   7 swiglu y = silu(a) * b
//  8 copy  y = a (a row stride of 0 broadcasts one row)
// y may alias a (in place).
#extension GL_GOOGLE_include_directive : require
#include "common.glsl"

layout(local_size_x_id = 0, local_size_y = 1, local_size_z = 1) in;
layout(set = 0, binding = 0) readonly buffer A { float a[]; };
layout(set = 0, binding = 1) readonly buffer B { float b[]; };
layout(set = 0, binding = 2) readonly buffer C { float c[]; };
layout(set = 0, binding = 3) buffer Y { float y[]; };

layout(push_constant) uniform PC {
  uint rows, cols;
  uint a_off, a_stride, b_off, b_stride, c_off, y_off, y_stride;
  uint op;
  float s0, s1, s2;
} pc;

void main() {
  const uint total = pc.rows * pc.cols;
  const uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
  for (uint idx = gl_GlobalInvocationID.x; idx < total; idx += step) {
    uint r = idx / pc.cols, col = idx % pc.cols;
    float av = a[pc.a_off + r * pc.a_stride + col];
    float res;
    switch (pc.op) {
      case 0u: res = gelu_tanh(av); break;
      case 1u: res = silu(av); break;
      case 2u: res = av + b[pc.b_off + r * pc.b_stride + col]; break;
      case 3u: res = av * b[pc.b_off + r * pc.b_stride + col]; break;
      case 4u: res = fma(pc.s0, b[pc.b_off + r * pc.b_stride + col], av); break;
      case 5u: {
        float e = b[pc.b_off + r * pc.b_stride + col];
        float x0 = (av - sqrt(1.0 - pc.s0) * e) / sqrt(pc.s0);
        if (pc.s2 > 0.0) x0 = clamp(x0, -pc.s2, pc.s2);
        res = sqrt(pc.s1) * x0 + sqrt(1.0 - pc.s1) * e;
        break;
      }
      case 6u: res = fma(b[pc.b_off + r * pc.b_stride + col], c[pc.c_off + col], av); break;
      case 7u: res = silu(av) * b[pc.b_off + r * pc.b_stride + col]; break;
      default: res = av; break;
    }
    y[pc.y_off + r * pc.y_stride + col] = res;
  }
}
