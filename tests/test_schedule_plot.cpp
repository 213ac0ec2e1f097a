// The schedule timeline PNG (eval/schedule_plot.h) and its canvas / bitmap font: sizes,
// band colours per step, curve rows for known values, and the PNG on disk.
#include <doctest/doctest.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <set>
#include <tuple>

#include "test_helpers.h"
#include "eval/bitmap_font.h"
#include "eval/canvas.h"
#include "eval/schedule_plot.h"

using namespace evla;
using eval::Rgb;

namespace {

// n steps with lB = s % 5, lH = s % 3, rho rising linearly from 0.9 to 1.0, speeds zero.
std::vector<sched::StepRecord> synthetic(int n) {
  std::vector<sched::StepRecord> r(n);
  for (int s = 0; s < n; ++s) {
    r[s].decision = {s % 5, s % 3};
    r[s].xi.rho = 0.9f + 0.1f * float(s) / float(n - 1);
    r[s].flops = 1e6;
  }
  return r;
}

// Expected row of normalised value v, written out from the layout's documented geometry
// (value 1 on the panel's top row, 0 on its bottom row).
int expected_row(const eval::ScheduleLayout& L, double v) {
  return L.panel_y + int(std::lround((1.0 - v) * (L.panel_h - 1)));
}

std::string str(Rgb c) {
  return std::to_string(c.r) + "," + std::to_string(c.g) + "," + std::to_string(c.b);
}

}  // namespace

TEST_CASE("schedule plot: image size follows the number of steps") {
  const auto recs = synthetic(30);
  eval::Canvas c = eval::render_schedule(recs, "size");
  const eval::ScheduleLayout L = eval::schedule_layout(30);
  CHECK(c.width() == L.width);
  CHECK(c.height() == L.height);
  CHECK(L.step_px == 16);  // 960 / 30 = 32, capped at 16 px per step
  CHECK(c.width() == 600);  // 30 + 30 * 16 + 12 = 522 is below the legend's minimum width
  CHECK(eval::schedule_layout(60).step_px == 16);
  CHECK(eval::schedule_layout(60).width == 30 + 60 * 16 + 12);  // left margin + steps + right margin
  // Short episodes keep a minimum width for the legend; long ones stay about 1000 px wide.
  CHECK(eval::schedule_layout(3).width == 600);
  CHECK(eval::schedule_layout(3).step_px == 16);
  CHECK(eval::schedule_layout(1000).step_px == 2);
  CHECK(eval::schedule_layout(1000).width == 30 + 2000 + 12);
}

TEST_CASE("schedule plot: each step's band pixels have the colour of that step's levels") {
  std::set<std::tuple<int, int, int>> distinct;
  for (int l = 0; l < 5; ++l) distinct.insert({eval::backbone_colour(l).r, eval::backbone_colour(l).g, eval::backbone_colour(l).b});
  for (int l = 0; l < 3; ++l) distinct.insert({eval::head_colour(l).r, eval::head_colour(l).g, eval::head_colour(l).b});
  REQUIRE(distinct.size() == 8);  // otherwise the checks below could pass by accident

  auto recs = synthetic(30);
  recs[7].decision = {4, 2};  // break the pattern once
  eval::Canvas c = eval::render_schedule(recs, "bands");
  const eval::ScheduleLayout L = eval::schedule_layout(30);
  for (int s = 0; s < 30; ++s) {
    INFO("step " << s);
    for (int dx : {0, L.step_px / 2, L.step_px - 1}) {
      const int x = L.step_x0(s) + dx;
      CHECK(str(c.at(x, L.backbone_y + L.band_h / 2)) == str(eval::backbone_colour(recs[s].decision.backbone)));
      CHECK(str(c.at(x, L.head_y + L.band_h / 2)) == str(eval::head_colour(recs[s].decision.head)));
    }
  }
}

TEST_CASE("schedule plot: a forced full step is marked on top of its backbone cell") {
  auto recs = synthetic(10);
  recs[4].forced_full = true;
  eval::Canvas c = eval::render_schedule(recs, "forced");
  const eval::ScheduleLayout L = eval::schedule_layout(10);
  CHECK(str(c.at(L.step_center(4), L.backbone_y)) == "0,0,0");
  CHECK(str(c.at(L.step_center(5), L.backbone_y)) == str(eval::backbone_colour(recs[5].decision.backbone)));
  CHECK(str(c.at(L.step_center(4), L.backbone_y + L.band_h - 1)) == str(eval::backbone_colour(recs[4].decision.backbone)));
}

TEST_CASE("schedule plot: curve pixels lie at the rows of known values") {
  const int n = 30;
  auto recs = synthetic(n);
  for (int s = 0; s < n; ++s) recs[s].xi.v_trans = 1.0f;
  recs[20].xi.v_trans = 2.0f;  // the maximum: v_trans is divided by it, so 1.0 -> 0.5
  eval::Canvas c = eval::render_schedule(recs, "curves");
  const eval::ScheduleLayout L = eval::schedule_layout(n);
  const Rgb rho = eval::curve_colour(0), vt = eval::curve_colour(1);
  // rho is min-max normalised: step s has value s / (n - 1).
  for (int s : {0, 10, 15, 29}) {
    INFO("step " << s);
    const int row = expected_row(L, double(s) / (n - 1));
    CHECK(str(c.at(L.step_center(s), row)) == str(rho));
    // Nowhere else in that column, except where the rho line passes (within a few rows).
    for (int y = L.panel_y; y < L.panel_y + L.panel_h; ++y)
      if (c.at(L.step_center(s), y) == rho) CHECK(std::abs(y - row) <= 3);
  }
  CHECK(str(c.at(L.step_center(20), L.panel_y)) == str(vt));               // 2.0 / 2.0 = 1: top row
  CHECK(str(c.at(L.step_center(5), expected_row(L, 0.5))) == str(vt));    // 1.0 / 2.0
  CHECK(expected_row(L, 0.5) == L.panel_y + 75);                          // 0.5 * 149 rounds to 75
}

TEST_CASE("schedule plot: rho that was not measured (NaN) draws no rho curve") {
  auto recs = synthetic(12);
  for (auto& r : recs) r.xi.rho = std::numeric_limits<float>::quiet_NaN();
  eval::Canvas c = eval::render_schedule(recs, "nan");
  const eval::ScheduleLayout L = eval::schedule_layout(12);
  int rho_pixels = 0;
  for (int y = L.panel_y; y < L.panel_y + L.panel_h; ++y)
    for (int x = 0; x < c.width(); ++x) rho_pixels += c.at(x, y) == eval::curve_colour(0);
  CHECK(rho_pixels == 0);
  const auto v = eval::normalised_curves(recs);
  CHECK(std::isnan(v[0][3]));
  CHECK(v[1][3] == 0.0);  // all-zero speeds: bottom row
}

TEST_CASE("schedule plot: canvas text draws the 5x7 glyphs, clipped at the edges") {
  eval::Canvas c(20, 10);
  const Rgb ink{1, 2, 3};
  const int end = c.text(1, 1, "L", ink);
  CHECK(end == 1 + eval::kGlyphAdvance);
  for (int row = 0; row < 7; ++row) CHECK(c.at(1, 1 + row) == ink);   // L: left column
  for (int col = 0; col < 5; ++col) CHECK(c.at(1 + col, 7) == ink);   // and bottom row
  CHECK(c.at(2, 1) == Rgb{255, 255, 255});
  CHECK(eval::glyph('l') == eval::glyph('L'));
  CHECK(eval::glyph('~') == eval::glyph('?'));  // no glyph: '?'
  c.text(15, 5, "WW", ink);                      // runs off the canvas: clipped, no crash
  c.line(-5, -5, 30, 30, ink);
  CHECK(c.at(0, 0) == ink);
  CHECK(c.at(9, 9) == ink);
}

TEST_CASE("schedule plot: the PNG on disk has the canvas size") {
  test::TempDir dir("plot");
  const auto recs = synthetic(40);
  eval::Canvas c = eval::render_schedule(recs, "png");
  const std::string path = dir.str("t.png");
  c.write_png(path);
  std::ifstream f(path, std::ios::binary);
  unsigned char h[24] = {};
  f.read(reinterpret_cast<char*>(h), 24);
  REQUIRE(f.good());
  CHECK(h[1] == 'P');
  CHECK(h[2] == 'N');
  CHECK(h[3] == 'G');
  const int w = (h[16] << 24) | (h[17] << 16) | (h[18] << 8) | h[19];
  const int ht = (h[20] << 24) | (h[21] << 16) | (h[22] << 8) | h[23];
  CHECK(w == c.width());
  CHECK(ht == c.height());
}
