#!/usr/bin/env bash
# The MPI tests (ctest runs them when the build has MPI): evla eval under `mpirun -np 2` writes the
# same JSON, markdown, --calls lines and plots as one process (timing fields aside), `-np 1` as a
# plain run; a rank that fails ends the job with a message naming its rank and episode, not a hang;
# --trace is refused under mpirun; evla train-scheduler on 2 ranks writes the same weights and log
# as one process, also when resumed from a checkpoint. Usage: tools/test-mpi.sh EVLA [MPIEXEC]
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
evla="${1:?usage: tools/test-mpi.sh EVLA [MPIEXEC]}"
mpiexec="${2:-mpirun}"
command -v jq >/dev/null || { echo "test-mpi: jq not found (apt-get install jq)" >&2; exit 1; }
launch=("$mpiexec" --oversubscribe)
[ "$(id -u)" -eq 0 ] && launch+=(--allow-run-as-root)
export OPENBLAS_NUM_THREADS=1
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
model="$here/models/tiny-gr00t-wrist"
args=(eval --model "$model" --tasks pick_place,conveyor_pick --episodes 3 --seed 21 --threads 1 --latency flops
      --scheduler "learned:$model/scheduler.safetensors" --level1 camera --probe last-probe --head-reuse aligned
      --call-every 1 --ensemble act:-0.5 --deviation --plot-episodes 2)
run() {  # run NAME LAUNCHER...: one evaluation writing every output into $tmp/NAME
  local name="$1"; shift
  mkdir -p "$tmp/$name.plots"
  timeout 300 "$@" "$evla" "${args[@]}" --json "$tmp/$name.json" --markdown "$tmp/$name.md" \
    --calls "$tmp/$name.calls" --plot "$tmp/$name.plots" > "$tmp/$name.out" 2>&1 ||
    { cat "$tmp/$name.out" >&2; echo "test-mpi: FAIL: the $name run failed" >&2; exit 1; }
}
fail() { echo "test-mpi: FAIL: $*" >&2; exit 1; }
# Fields that depend on timing: per-call wall time, latency and Hz.
json_view() { jq -S 'del(.tasks[].latency_ms, .tasks[].hz)' "$1"; }
calls_view() { jq -c 'del(.wall_ms)' "$1"; }
md_view() { sed -E 's/\| [0-9.]+ \| [0-9.]+ \| ([^|]*) \|$/| \1 |/' "$1"; }
plots_view() { (cd "$1" && md5sum $(ls | sort)); }
run one
run np1 "${launch[@]}" -np 1
run np2 "${launch[@]}" -np 2
[ "$(jq '.tasks | length' "$tmp/one.json")" = 3 ] || fail "one.json has no 2 task rows + average"
[ "$(wc -l < "$tmp/one.calls")" -gt 100 ] || fail "one.calls has too few call lines"
[ "$(ls "$tmp/one.plots" | wc -l)" = 8 ] || fail "expected 8 plot files (2 tasks x 2 episodes x 2), got $(ls "$tmp/one.plots" | wc -l)"
for n in np1 np2; do
  diff <(json_view "$tmp/one.json") <(json_view "$tmp/$n.json") || fail "$n: JSON differs from one process"
  diff <(calls_view "$tmp/one.calls") <(calls_view "$tmp/$n.calls") >/dev/null || fail "$n: --calls lines differ"
  diff <(md_view "$tmp/one.md") <(md_view "$tmp/$n.md") || fail "$n: markdown differs"
  diff <(plots_view "$tmp/one.plots") <(plots_view "$tmp/$n.plots") || fail "$n: plots differ"
done
grep -q "2 ranks, episodes split by index" "$tmp/np2.out" || fail "np2 does not say it ran on 2 ranks"
grep -q "ranks" "$tmp/one.out" && fail "a plain run mentions ranks"
# A failing rank: episode index 1 (seed 22) runs on rank 1.
set +e
EVLA_EVAL_FAULT_EPISODE=22 timeout 120 "${launch[@]}" -np 2 "$evla" "${args[@]}" > "$tmp/fault.out" 2>&1
rc=$?
set -e
[ "$rc" = 124 ] && fail "a failing rank left the job hanging"
[ "$rc" != 0 ] || fail "a failing rank ended with exit status 0"
grep -q "rank 1 of 2: evla eval: task pick_place, episode seed 22: EVLA_EVAL_FAULT_EPISODE" "$tmp/fault.out" ||
  { cat "$tmp/fault.out" >&2; fail "the failure does not name rank 1 and episode seed 22"; }
set +e
timeout 120 "${launch[@]}" -np 2 "$evla" "${args[@]}" --trace "$tmp/t.json" > "$tmp/trace.out" 2>&1
rc=$?
set -e
[ "$rc" != 0 ] && grep -q -- "--trace under mpirun" "$tmp/trace.out" || fail "--trace under mpirun was not refused"
# Any other command refuses to run as several ranks.
set +e
timeout 120 "${launch[@]}" -np 2 "$evla" info "$model" > "$tmp/info.out" 2>&1
rc=$?
set -e
[ "$rc" != 0 ] && grep -q "does not split its work across ranks" "$tmp/info.out" || fail "evla info under mpirun -np 2 was not refused"
# train-scheduler: rollouts split across 2 ranks, rank 0's update broadcast; then resumed.
targs=(train-scheduler --model "$model" --stage 1 --n-steps 96 --tasks pick_place,conveyor_pick --eval-every 1
       --eval-episodes 1 --threads 1 --call-every 4 --seed 1234567)
train() {  # train NAME ITERATIONS [--resume FILE] LAUNCHER...
  local name="$1" its="$2"; shift 2
  local extra=()
  if [ "${1:-}" = --resume ]; then extra=(--resume "$2"); shift 2; fi
  timeout 300 "$@" "$evla" "${targs[@]}" --iterations "$its" "${extra[@]}" --out "$tmp/$name.safetensors" \
    --log "$tmp/$name.jsonl" > "$tmp/$name.out" 2>&1 ||
    { cat "$tmp/$name.out" >&2; fail "the $name training failed"; }
}
train t_one 2
train t_np2 2 "${launch[@]}" -np 2
cmp "$tmp/t_one.safetensors" "$tmp/t_np2.safetensors" || fail "train-scheduler: 2 ranks wrote other weights than one process"
diff <(jq -c 'del(.seconds)' "$tmp/t_one.jsonl") <(jq -c 'del(.seconds)' "$tmp/t_np2.jsonl") ||
  fail "train-scheduler: the 2-rank log differs"
[ "$(grep -c "^\[stage 1\] iteration" "$tmp/t_np2.out")" = 2 ] || fail "train-scheduler: rank 0 alone should print the 2 iterations"
cp "$tmp/t_one.safetensors" "$tmp/ckpt.safetensors"
train r_one 3 --resume "$tmp/ckpt.safetensors"
train r_np2 3 --resume "$tmp/ckpt.safetensors" "${launch[@]}" -np 2
cmp "$tmp/r_one.safetensors" "$tmp/r_np2.safetensors" || fail "train-scheduler --resume: 2 ranks differ from one process"
cmp -s "$tmp/r_one.safetensors" "$tmp/t_one.safetensors" && fail "train-scheduler --resume: the third iteration changed nothing"
echo "test-mpi: eval and train-scheduler under mpirun -np 1 / -np 2 equal one process (JSON, markdown, calls, plots; weights, log, resume); a failing rank is named"
