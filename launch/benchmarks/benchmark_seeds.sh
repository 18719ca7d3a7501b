#!/usr/bin/env bash
# The grouped-seed table of results/benchmark_learners.md: every agent at N = 2, 3, 4
# seeds in one process (`launch/benchmarks/benchmark.py --seeds N`, which measures the single seed
# in the same process first). Raw outputs go to results/benchmark_seeds/<agent>_<N>.txt;
# the table is printed in markdown.
#
#   launch/benchmarks/benchmark_seeds.sh                 # all agents
#   AGENTS="cpq bcq_lag" SEEDS="2 4" launch/benchmarks/benchmark_seeds.sh
set -u
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
OUT=results/benchmark_seeds
mkdir -p "$OUT"
AGENTS=${AGENTS:-$("$PY" -c 'from cpq_acme.agents import registry; print(*registry.AGENTS)')}
SEEDS=${SEEDS:-"2 3 4"}
CALLS=${CALLS:-10}
for agent in $AGENTS; do
  for n in $SEEDS; do
    TF_CPP_MIN_LOG_LEVEL=2 timeout 900 "$PY" launch/benchmarks/benchmark.py --agent "$agent" --seeds "$n" \
      --calls "$CALLS" > "$OUT/${agent}_$n.txt" 2>&1 || echo "$agent $n failed" >&2
  done
done
echo "| agent | seeds | single seed, updates/s | group, summed updates/s | speedup | group GFLOP/s | % of the one-thread matmul probe x threads |"
echo "|---|---|---|---|---|---|---|"
for agent in $AGENTS; do
  for n in $SEEDS; do
    f="$OUT/${agent}_$n.txt"
    single=$(sed -n 's/^single_seed_updates_per_second: //p' "$f")
    group=$(sed -n 's/^updates_per_second: //p' "$f")
    speedup=$(sed -n 's/^group_speedup: \([0-9.]*\)x.*/\1/p' "$f")
    achieved=$(grep 'seeds, one process.*achieved' "$f" | sed 's/.*achieved \([0-9.]*\) GFLOP.*(\([0-9]*\)% of it)/\1 | \2/')
    echo "| $agent | $n | $single | $group | ${speedup}x | $achieved |"
  done
done
