#!/usr/bin/env bash
# The measurements of docs/sweeps.md: the same sweeps with 1 and 2 local Ray workers, with and
# without thread pinning, and their trials' plain commands run one after another without Ray.
# Usage: bash examples/sweep_scaleout.sh [OUTDIR] ["eval train"]   (one summary line per run)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-runs/scaleout}"
mkdir -p "$out"
run() {  # NAME FILE ARGS...: one sweep, its summary line
  local name="$1" file="$2"; shift 2
  local t0; t0=$(date +%s.%N)
  vapf-sweep "$file" --out "$out/$name" --overwrite "$@" > "$out/$name.log" 2>&1 || true
  printf '%-28s wall %6.1f s | %s\n' "$name" "$(echo "$(date +%s.%N) - $t0" | bc)" \
    "$(grep -o 'trials finished in .*CPU time [0-9.]* s' "$out/$name.log" || echo FAILED)"
}
plain() {  # NAME FILE: the trials' commands one after another, no Ray
  local name="$1" file="$2" t0
  vapf-sweep "$file" --out "$out/$name" --print-commands | grep -v '^vapf-sweep' > "$out/$name.sh"
  rm -rf "$out/$name"
  t0=$(date +%s.%N)
  bash "$out/$name.sh" > "$out/$name.log" 2>&1
  printf '%-28s wall %6.1f s | %s commands without Ray\n' "$name" "$(echo "$(date +%s.%N) - $t0" | bc)" \
    "$(wc -l < "$out/$name.sh")"
}
what="${2:-eval train}"
for rep in 1 2; do
  if [[ " $what " == *" eval "* ]]; then
    plain "eval-plain-$rep" "$here/sweep_eval.yaml"
    run "eval-w1-$rep" "$here/sweep_eval.yaml" --workers 1
    run "eval-w2-$rep" "$here/sweep_eval.yaml" --workers 2
  fi
  if [[ " $what " == *" train "* ]]; then
    plain "train-plain-$rep" "$here/sweep_scaleout.yaml"
    run "train-w1-$rep" "$here/sweep_scaleout.yaml" --workers 1
    run "train-w2-$rep" "$here/sweep_scaleout.yaml" --workers 2
    run "train-w2-unpinned-$rep" "$here/sweep_scaleout.yaml" --workers 2 --no-pin-threads
  fi
done
