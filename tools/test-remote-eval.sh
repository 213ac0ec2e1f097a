#!/usr/bin/env bash
# `evla eval --remote` end to end from the command line: evla serve (openpi, then gr00t) with the
# learned scheduler on a free port, the same evaluation through the wire and in process; their
# per-episode results (success, calls, FLOPs) must be equal. Needs build/evla.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
M=models/tiny-gr00t-wrist
L="--head-reuse aligned --probe last-probe --level1 camera"  # as the scheduler was trained
E="--model $M --tasks pick_place,close_drawer --episodes 2 --seed 31 --call-every 1 --ensemble act:-0.5 --latency flops --threads 1"
tmp=$(mktemp -d)
pid=
trap '[ -n "$pid" ] && kill "$pid" 2>/dev/null; rm -rf "$tmp"' EXIT
export OPENBLAS_NUM_THREADS=1
build/evla eval $E --scheduler learned:$M/scheduler.safetensors $L --json "$tmp/local.json" > /dev/null 2>&1
for proto in openpi gr00t; do
  build/evla serve --model $M --protocol $proto --port 0 --threads 1 --scheduler learned:$M/scheduler.safetensors \
    $L --execute-actions 1 > "$tmp/serve.log" 2>&1 &
  pid=$!
  url=
  for _ in $(seq 1 100); do
    url=$(grep -o -E '(ws|tcp)://127\.0\.0\.1:[0-9]+' "$tmp/serve.log" | head -1 || true)
    [ -n "$url" ] && break
    sleep 0.2
  done
  [ -n "$url" ] || { cat "$tmp/serve.log" >&2; echo "test-remote-eval: the $proto server did not start" >&2; exit 1; }
  build/evla eval $E --remote "$url" --json "$tmp/remote.json" 2>/dev/null | grep "evla eval: remote"
  kill "$pid"; wait "$pid" 2>/dev/null || true; pid=
  /usr/bin/python3 - "$tmp/local.json" "$tmp/remote.json" "$proto" <<'PY'
import json, sys
a, b = (json.load(open(p))["tasks"] for p in sys.argv[1:3])
for x, y in zip(a, b):
    if x["per_episode"] != y["per_episode"]:
        sys.exit(f"test-remote-eval: {sys.argv[3]}: {x['task']} differs: {x['per_episode']} vs {y['per_episode']}")
print(f"test-remote-eval: {sys.argv[3]}: per-episode results equal the in-process run ({sum(len(x['per_episode']) for x in a)} episodes)")
PY
done
