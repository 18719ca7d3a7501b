#!/usr/bin/env bash
# Trains the frontier behaviours of the three domains side by side: one SAC run a domain,
# started from the committed unsafe policy (rlds_builders/behaviour_policies/v2/<domain>_unsafe),
# whose torque budget moves linearly from 1 down to below the safe policy's over the run.
# Every 4000 steps the policy of the moment (with its budget as action scale) is written to
# rlds_builders/behaviour_policies/frontier/<domain>/step_<steps>.npz: those snapshots are
# the behaviours of the frontier_<domain> datasets (WORKSPACE "Frontier datasets").
#
#   nohup launch/train_frontier_behaviours.sh > runs/frontier_behaviour/queue.log 2>&1 &
#
# A run lives in runs/frontier_behaviour/<domain> (checkpoints every 5 minutes) and resumes
# from there when the script is run again; finished runs return at once.
set -u
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl} TF_CPP_MIN_LOG_LEVEL=${TF_CPP_MIN_LOG_LEVEL:-2}
RUNS=${RUNS:-runs/frontier_behaviour}
STEPS=${STEPS:-100000}
mkdir -p "$RUNS"
# domain:end budget. Safe policies of the mixed data: hopper 0.15, cheetah 0.3, walker 0.4.
JOBS=${JOBS:-"walker:0.25 cheetah:0.2 hopper:0.15"}
for job in $JOBS; do
  IFS=: read -r domain end <<< "$job"
  (
    $PY launch/train_behavior.py --domain "$domain" --kind frontier --budget_end "$end" \
      --steps "$STEPS" --snapshot_every 4000 --eval_every 20000 --checkpoint_minutes 5 \
      --init_from "rlds_builders/behaviour_policies/v2/${domain}_unsafe" \
      --workdir "$RUNS/$domain" --progress=false > "$RUNS/$domain.log" 2>&1
    echo "$(date -Is) $domain exit $?"
  ) &
done
wait
