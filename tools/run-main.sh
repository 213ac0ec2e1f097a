#!/usr/bin/env bash
# The README's main job: set up (Debian packages, build), then drive the simulated arm with the
# policy at full compute and with the ElegantVLA scheduler, printing success, FLOPs speedup,
# latency and Hz side by side. Options: EPISODES (per task, default 3), SCHEDULER (default: the
# committed learned scheduler if present, else the threshold teacher with the model's tuned
# thresholds, threshold.txt), MODEL (default
# models/tiny-gr00t), LATENCY (default flops: the robot-72ms device profile), BACKEND (cpu, auto or
# vulkan; default cpu: on a machine with only lavapipe, Vulkan runs ~50x slower than the CPU).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ -x "$here/build/evla" ] || bash "$here/tools/setup.sh"
cmake --build "$here/build" -j"$(nproc)"
evla="$here/build/evla"
model="${MODEL:-$here/models/tiny-gr00t}"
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
  elif [ -f "$model/threshold.txt" ]; then sched="threshold:$(head -1 "$model/threshold.txt")"
  else sched="threshold"; fi
fi
"$evla" info "$model"
echo "== full compute"
"$evla" eval --model "$model" --tasks all --episodes "$episodes" --scheduler full --latency "$latency" --backend "$backend"
echo "== ElegantVLA scheduler: $sched"
"$evla" eval --model "$model" --tasks all --episodes "$episodes" --scheduler "$sched" --latency "$latency" --backend "$backend" --deviation
