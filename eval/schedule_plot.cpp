#include "eval/schedule_plot.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>

namespace evla::eval {
namespace {

constexpr Rgb kInk{30, 30, 30}, kGrid{215, 215, 215}, kFrame{150, 150, 150}, kForced{0, 0, 0};
constexpr int kLegendRow = 12;

std::string fmt(const char* f, double v) {
  char b[32];
  std::snprintf(b, sizeof(b), f, v);
  return b;
}

// A legend entry: a coloured 8x8 box and its label; returns the x of the next entry.
int legend_item(Canvas& c, int x, int y, Rgb colour, const std::string& label) {
  c.fill_rect(x, y, 8, 8, colour);
  return c.text(x + 11, y + 1, label, kInk) + 12;
}

}  // namespace

int ScheduleLayout::value_row(double v) const {
  v = std::clamp(v, 0.0, 1.0);
  return panel_y + static_cast<int>(std::lround((1.0 - v) * (panel_h - 1)));
}

ScheduleLayout schedule_layout(int steps) {
  ScheduleLayout l;
  l.steps = std::max(1, steps);
  l.left = 30;
  // Wide enough to tell steps apart, narrow enough that a long episode stays about 1000 px.
  l.step_px = std::clamp(960 / l.steps, 2, 16);
  l.width = std::max(l.left + l.steps * l.step_px + 12, 600);
  l.band_h = 20;
  l.backbone_y = 18;
  l.head_y = l.backbone_y + l.band_h + 4;
  l.panel_y = l.head_y + l.band_h + 10;
  l.panel_h = 150;
  l.legend_y = l.panel_y + l.panel_h + 20;
  l.height = l.legend_y + 3 * kLegendRow + 4;
  return l;
}

Rgb backbone_colour(int level) {
  // Warm (expensive, full) to cool (cheap, reuse).
  static constexpr Rgb c[] = {{200, 40, 40}, {240, 140, 30}, {225, 200, 50}, {110, 190, 80}, {40, 140, 140}};
  return c[std::clamp(level, 0, 4)];
}

Rgb head_colour(int level) {
  static constexpr Rgb c[] = {{40, 60, 160}, {110, 140, 225}, {185, 205, 245}};
  return c[std::clamp(level, 0, 2)];
}

Rgb curve_colour(int curve) {
  static constexpr Rgb c[] = {{20, 20, 20}, {200, 30, 160}, {20, 160, 210}, {150, 90, 20}};
  return c[std::clamp(curve, 0, kCurves - 1)];
}

std::vector<std::vector<double>> normalised_curves(const std::vector<sched::StepRecord>& r) {
  const size_t n = r.size();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  std::vector<std::vector<double>> v(kCurves, std::vector<double>(n, nan));
  for (size_t i = 0; i < n; ++i) {
    v[0][i] = r[i].xi.rho;
    v[1][i] = r[i].xi.v_trans;
    v[2][i] = r[i].xi.v_rot;
    v[3][i] = r[i].xi.v_grip;
  }
  for (int k = 0; k < kCurves; ++k) {
    double lo = std::numeric_limits<double>::infinity(), hi = -lo;
    for (double x : v[k])
      if (std::isfinite(x)) lo = std::min(lo, x), hi = std::max(hi, x);
    if (k > 0) lo = 0;  // speeds: divided by their maximum
    for (double& x : v[k]) {
      if (!std::isfinite(x)) continue;
      if (hi - lo > 1e-12) x = (x - lo) / (hi - lo);
      else x = k == 0 ? 1.0 : 0.0;  // constant rho: top row; all-zero speeds: bottom row
    }
  }
  return v;
}

Canvas render_schedule(const std::vector<sched::StepRecord>& r, const std::string& title) {
  const int n = static_cast<int>(r.size());
  const ScheduleLayout L = schedule_layout(n);
  Canvas c(L.width, L.height);
  c.text(4, 4, title, kInk);

  // Level bands; a forced full step gets a black strip on top of its backbone cell.
  c.text(4, L.backbone_y + 7, "LB", kInk);
  c.text(4, L.head_y + 7, "LH", kInk);
  for (int s = 0; s < n; ++s) {
    c.fill_rect(L.step_x0(s), L.backbone_y, L.step_px, L.band_h, backbone_colour(r[s].decision.backbone));
    c.fill_rect(L.step_x0(s), L.head_y, L.step_px, L.band_h, head_colour(r[s].decision.head));
    if (r[s].forced_full) c.fill_rect(L.step_x0(s), L.backbone_y, L.step_px, 3, kForced);
  }

  // Curve panel: frame just outside the value rows, grid at 0, 0.5 and 1.
  const int x0 = L.left, x1 = L.left + std::max(1, n) * L.step_px - 1;
  for (double g : {0.0, 0.5, 1.0}) c.line(x0, L.value_row(g), x1, L.value_row(g), kGrid);
  c.line(x0 - 1, L.panel_y - 1, x1 + 1, L.panel_y - 1, kFrame);
  c.line(x0 - 1, L.panel_y + L.panel_h, x1 + 1, L.panel_y + L.panel_h, kFrame);
  c.line(x0 - 1, L.panel_y - 1, x0 - 1, L.panel_y + L.panel_h, kFrame);
  c.line(x1 + 1, L.panel_y - 1, x1 + 1, L.panel_y + L.panel_h, kFrame);
  c.text(x0 - 10, L.value_row(1.0), "1", kInk);
  c.text(x0 - 10, L.value_row(0.0) - 6, "0", kInk);

  // Step numbers: the smallest "nice" spacing whose labels do not collide.
  int every = 1;
  for (int k : {1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000})
    if (k * L.step_px >= 36) { every = k; break; }
  for (int s = 0; s < n; s += every) {
    const int x = L.step_center(s), y = L.panel_y + L.panel_h + 1;
    c.line(x, y, x, y + 2, kFrame);
    const std::string lab = std::to_string(s);
    c.text(x - Canvas::text_width(lab) / 2, y + 4, lab, kInk);
  }

  // Curves, rho last so that it stays on top.
  const auto v = normalised_curves(r);
  for (int k : {3, 2, 1, 0}) {
    for (int s = 0; s < n; ++s) {
      if (!std::isfinite(v[k][s])) continue;
      const int xa = L.step_center(s), ya = L.value_row(v[k][s]);
      if (s + 1 < n && std::isfinite(v[k][s + 1])) c.line(xa, ya, L.step_center(s + 1), L.value_row(v[k][s + 1]), curve_colour(k));
      else c.set(xa, ya, curve_colour(k));
    }
  }

  // Legend: levels, forced-full marker, and each curve with its scale.
  int y = L.legend_y, x = c.text(4, y + 1, "BACKBONE LB:", kInk) + 8;
  static const char* const kB[] = {"0 FULL", "1 L0+LAST", "2 REUSE 1", "3 REUSE 2", "4 REUSE 3"};
  for (int i = 0; i < 5; ++i) x = legend_item(c, x, y, backbone_colour(i), kB[i]);
  x = legend_item(c, x, y, kForced, "FORCED FULL");
  y += kLegendRow;
  x = c.text(4, y + 1, "HEAD LH:", kInk) + 8;
  static const char* const kH[] = {"0 ALL FRESH", "1 REUSE 1..M-2", "2 REUSE 1..M-1"};
  for (int i = 0; i < 3; ++i) x = legend_item(c, x, y, head_colour(i), kH[i]);
  y += kLegendRow;
  x = c.text(4, y + 1, "CURVES:", kInk) + 8;
  double lo[kCurves], hi[kCurves];
  for (int k = 0; k < kCurves; ++k) {
    lo[k] = std::numeric_limits<double>::infinity(), hi[k] = -lo[k];
    for (const auto& rec : r) {
      const double val = k == 0 ? rec.xi.rho : k == 1 ? rec.xi.v_trans : k == 2 ? rec.xi.v_rot : rec.xi.v_grip;
      if (std::isfinite(val)) lo[k] = std::min(lo[k], val), hi[k] = std::max(hi[k], val);
    }
  }
  const bool have_rho = std::isfinite(lo[0]);
  x = legend_item(c, x, y, curve_colour(0),
                  have_rho ? "RHO " + fmt("%.3f", lo[0]) + "-" + fmt("%.3f", hi[0]) : std::string("RHO N/A"));
  static const char* const kC[] = {"", "V_TRANS /", "V_ROT /", "V_GRIP /"};
  for (int k = 1; k < kCurves; ++k)
    x = legend_item(c, x, y, curve_colour(k), kC[k] + fmt("%.2f", std::isfinite(hi[k]) ? hi[k] : 0.0));
  return c;
}

}  // namespace evla::eval
