#!/usr/bin/env bash
# The README's main job: set up (Debian packages, build), then drive the simulated arm with the
# policy at full compute and with the ElegantVLA scheduler, printing success, FLOPs speedup,
# latency and Hz side by side. Options: EPISODES (per task, default 3), MODEL (default
# models/tiny-gr00t-wrist: the two-camera model that solves the tasks; models/tiny-gr00t and
# tiny-cogact are the one-camera controls that ignore the image), SCHEDULER (default: the model's
# committed learned scheduler, scheduler.safetensors, else the static stride-3), CADENCE (a policy
# call every N control ticks, default 1), ENSEMBLE (temporal ensembling of the overlapping
# chunks, default act:-0.5; docs/SIM.md), HEAD_REUSE (default aligned) and PROBE (default
# last-probe: the settings the committed scheduler was trained under; docs/SCHEDULER.md), LEVEL1
# (the level-1 form; default: the one a learned scheduler file was trained under, from its info
# metadata, else residual: tiny-gr00t-wrist's is camera, docs/SCHEDULER.md), LATENCY
# (default flops: the robot-72ms device profile), BACKEND (cpu, auto or vulkan; default cpu: on a
# machine with only lavapipe, Vulkan is much slower than the CPU; docs/VULKAN.md). Last, `evla bench
# eval` times both on the same episodes, interleaved: the wall-clock ratio per call.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ -x "$here/build/evla" ] || bash "$here/tools/setup.sh"
cmake --build "$here/build" -j"$(nproc)"
evla="$here/build/evla"
model="${MODEL:-$here/models/tiny-gr00t-wrist}"
cadence="${CADENCE:-1}"
ensemble="${ENSEMBLE:-act:-0.5}"
head_reuse="${HEAD_REUSE:-aligned}"
probe="${PROBE:-last-probe}"
episodes="${EPISODES:-3}"
latency="${LATENCY:-flops}"
backend="${BACKEND:-cpu}"
if [ ! -f "$model/model.safetensors" ]; then
  echo "run-main: no trained model at $model; running the bundled test model instead" >&2
  "$evla" info "$here/tests/data/golden_flow"
  "$evla" step --model "$here/tests/data/golden_flow" --steps 20 --print-actions
  exit 0
fi
sched="${SCHEDULER:-}"
if [ -z "$sched" ]; then
  if [ -f "$model/scheduler.safetensors" ]; then sched="learned:$model/scheduler.safetensors"
  else sched="stride-3"; fi
fi
# The level-1 form a learned scheduler was trained under: its safetensors header's info metadata.
trained_level1() {
  local f="${1#learned:}" n
  [ "$f" != "$1" ] && [ -f "$f" ] || { echo residual; return; }
  n=$(od -An -t u8 -N 8 "$f" | tr -d ' ')
  head -c $((8 + n)) "$f" | tail -c "$n" | jq -r '.__metadata__.info // "{}"' | jq -r '.level1 // "residual"'
}
level1="${LEVEL1:-$(trained_level1 "$sched")}"
"$evla" info "$model"
loop=(--call-every "$cadence" --ensemble "$ensemble" --latency "$latency" --backend "$backend")
echo "== full compute"
"$evla" eval --model "$model" --tasks all --episodes "$episodes" --scheduler full "${loop[@]}"
echo "== ElegantVLA scheduler: $sched (head reuse $head_reuse, $probe, level 1 $level1)"
"$evla" eval --model "$model" --tasks all --episodes "$episodes" --scheduler "$sched" --head-reuse "$head_reuse" \
  --probe "$probe" --level1 "$level1" "${loop[@]}" --deviation
echo "== wall clock per call: full compute and the scheduler on the same episodes, interleaved"
"$evla" bench eval --model "$model" --tasks all --episodes "$episodes" --scheduler full --scheduler "$sched" \
  --head-reuse "$head_reuse" --probe "$probe" --level1 "$level1" --call-every "$cadence" --ensemble "$ensemble" --latency "$latency" \
  --backend "$backend"
