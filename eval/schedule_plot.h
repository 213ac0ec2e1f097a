// The schedule timeline of one episode as a PNG: over the control steps (one column per policy
// call), a band coloured by the chosen backbone level lB (0-4) and one by the head level lH (0-2),
// then a panel with rho_t and the end-effector translation / rotation speed and the gripper speed
// as curves, and a legend of coloured boxes with 5x7 bitmap labels.
//
// Normalisation (each curve on its own scale, so all four are readable in one panel; the legend
// prints each scale): speeds are divided by their maximum over the episode (0 stays at the bottom;
// all-zero speeds lie on the bottom row); rho is min-max normalised over the episode
// ((rho - min) / (max - min); a constant rho is drawn on the top row), since it usually varies
// only in its second or third decimal. Non-finite values (rho without a CKA probe, at plain full
// compute) are not drawn.
#pragma once
#include <string>
#include <vector>

#include "scheduler/compute_ladder.h"
#include "eval/canvas.h"

namespace evla::eval {

// Where everything lies, so that tests (and readers) can find a step's column or a value's row.
struct ScheduleLayout {
  int steps = 0;
  int width = 0, height = 0;
  int left = 0, step_px = 0;      // step s covers columns [left + s*step_px, left + (s+1)*step_px)
  int backbone_y = 0, head_y = 0, band_h = 0;  // band rows [y, y + band_h)
  int panel_y = 0, panel_h = 0;   // curve rows [panel_y, panel_y + panel_h): value 1 on top
  int legend_y = 0;
  int step_x0(int s) const { return left + s * step_px; }
  int step_center(int s) const { return left + s * step_px + step_px / 2; }
  // Row of a normalised value v in [0, 1] (clamped).
  int value_row(double v) const;
};

ScheduleLayout schedule_layout(int steps);

Rgb backbone_colour(int level);
Rgb head_colour(int level);
// Curve colours: 0 rho, 1 v_trans, 2 v_rot, 3 v_grip.
Rgb curve_colour(int curve);

// The normalised curve values (kCurves x steps; NaN where not drawn), as described above.
constexpr int kCurves = 4;
std::vector<std::vector<double>> normalised_curves(const std::vector<sched::StepRecord>& records);

// Renders the timeline; title is printed at the top (upper-cased by the font).
Canvas render_schedule(const std::vector<sched::StepRecord>& records, const std::string& title);

}  // namespace evla::eval
