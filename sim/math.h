// Small fixed-size vector/matrix helpers for the simulation (double precision, no allocation).
#pragma once
#include <algorithm>
#include <cmath>

namespace evla::sim {

struct V3 {
  double x = 0, y = 0, z = 0;
  V3() = default;
  constexpr V3(double a, double b, double c) : x(a), y(b), z(c) {}
  double& operator[](int i) { return i == 0 ? x : (i == 1 ? y : z); }
  double operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
};
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 operator-(V3 a) { return {-a.x, -a.y, -a.z}; }
inline V3 operator*(V3 a, double s) { return {a.x * s, a.y * s, a.z * s}; }
inline V3 operator*(double s, V3 a) { return {a.x * s, a.y * s, a.z * s}; }
inline double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 cross(V3 a, V3 b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
inline double norm(V3 a) { return std::sqrt(dot(a, a)); }
inline V3 normalized(V3 a) {
  double n = norm(a);
  return n > 0 ? a * (1.0 / n) : V3{0, 0, 0};
}

// Row-major 3x3 rotation/matrix.
struct M3 {
  double m[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  static M3 identity() { return M3{}; }
  V3 col(int j) const { return {m[0][j], m[1][j], m[2][j]}; }
};
inline M3 operator*(const M3& a, const M3& b) {
  M3 r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = a.m[i][0] * b.m[0][j] + a.m[i][1] * b.m[1][j] + a.m[i][2] * b.m[2][j];
  return r;
}
inline V3 operator*(const M3& a, V3 v) {
  return {a.m[0][0] * v.x + a.m[0][1] * v.y + a.m[0][2] * v.z, a.m[1][0] * v.x + a.m[1][1] * v.y + a.m[1][2] * v.z,
          a.m[2][0] * v.x + a.m[2][1] * v.y + a.m[2][2] * v.z};
}
inline M3 transpose(const M3& a) {
  M3 r;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) r.m[i][j] = a.m[j][i];
  return r;
}
inline M3 rot_x(double t) {
  M3 r;
  double c = std::cos(t), s = std::sin(t);
  r.m[1][1] = c; r.m[1][2] = -s; r.m[2][1] = s; r.m[2][2] = c;
  return r;
}
inline M3 rot_y(double t) {
  M3 r;
  double c = std::cos(t), s = std::sin(t);
  r.m[0][0] = c; r.m[0][2] = s; r.m[2][0] = -s; r.m[2][2] = c;
  return r;
}
inline M3 rot_z(double t) {
  M3 r;
  double c = std::cos(t), s = std::sin(t);
  r.m[0][0] = c; r.m[0][1] = -s; r.m[1][0] = s; r.m[1][1] = c;
  return r;
}
// Rotation from a rotation vector (axis * angle), Rodrigues.
inline M3 rot_exp(V3 w) {
  double th = norm(w);
  if (th < 1e-12) return M3{};
  V3 k = w * (1.0 / th);
  double c = std::cos(th), s = std::sin(th), v = 1 - c;
  M3 r;
  r.m[0][0] = k.x * k.x * v + c;       r.m[0][1] = k.x * k.y * v - k.z * s; r.m[0][2] = k.x * k.z * v + k.y * s;
  r.m[1][0] = k.y * k.x * v + k.z * s; r.m[1][1] = k.y * k.y * v + c;       r.m[1][2] = k.y * k.z * v - k.x * s;
  r.m[2][0] = k.z * k.x * v - k.y * s; r.m[2][1] = k.z * k.y * v + k.x * s; r.m[2][2] = k.z * k.z * v + c;
  return r;
}
// The rotation nearest to r by Gram-Schmidt on its columns (x, then y, z = x cross y): products
// of many rotations drift off SO(3), and a drift that feeds back into itself grows without bound.
inline M3 from_columns(V3 x, V3 y, V3 z) {
  M3 r;
  for (int i = 0; i < 3; ++i) {
    r.m[i][0] = x[i];
    r.m[i][1] = y[i];
    r.m[i][2] = z[i];
  }
  return r;
}
inline M3 orthonormalized(const M3& r) {
  const V3 x = normalized(r.col(0));
  const V3 y = normalized(r.col(1) - x * dot(x, r.col(1)));
  return from_columns(x, y, cross(x, y));
}
// Rotation vector of a rotation matrix (inverse of rot_exp), angle in [0, pi].
inline V3 rot_log(const M3& r) {
  double tr = r.m[0][0] + r.m[1][1] + r.m[2][2];
  double c = std::clamp((tr - 1) * 0.5, -1.0, 1.0);
  double th = std::acos(c);
  V3 w{r.m[2][1] - r.m[1][2], r.m[0][2] - r.m[2][0], r.m[1][0] - r.m[0][1]};
  if (th < 1e-9) return w * 0.5;
  if (th > M_PI - 1e-6) {
    // Near pi: axis from the diagonal.
    V3 a{std::sqrt(std::max(0.0, (r.m[0][0] + 1) * 0.5)), std::sqrt(std::max(0.0, (r.m[1][1] + 1) * 0.5)),
         std::sqrt(std::max(0.0, (r.m[2][2] + 1) * 0.5))};
    if (r.m[0][1] < 0) a.y = -a.y;
    if (r.m[0][2] < 0) a.z = -a.z;
    return normalized(a) * th;
  }
  return w * (th / (2 * std::sin(th)));
}
// Extrinsic XYZ angles: r = Rz(yaw) * Ry(pitch) * Rx(roll).
inline V3 rpy_of(const M3& r) {
  double pitch = std::asin(std::clamp(-r.m[2][0], -1.0, 1.0));
  double roll = std::atan2(r.m[2][1], r.m[2][2]);
  double yaw = std::atan2(r.m[1][0], r.m[0][0]);
  return {roll, pitch, yaw};
}
inline M3 rot_rpy(double roll, double pitch, double yaw) { return rot_z(yaw) * rot_y(pitch) * rot_x(roll); }

struct Pose {
  V3 p;
  M3 r;
};
inline Pose operator*(const Pose& a, const Pose& b) { return {a.p + a.r * b.p, a.r * b.r}; }
inline Pose inverse(const Pose& a) {
  M3 rt = transpose(a.r);
  return {-(rt * a.p), rt};
}

inline double wrap_pi(double a) {
  while (a > M_PI) a -= 2 * M_PI;
  while (a < -M_PI) a += 2 * M_PI;
  return a;
}

}  // namespace evla::sim
