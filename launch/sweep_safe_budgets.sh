#!/usr/bin/env bash
# The torque-budget sweep of data version 2's safe behaviour policies: for each
# domain, SAC inside each torque budget k (train_behavior.py --torque_budget k: the
# environment applies k * action, so no step costs more than k), fine-tuned from the
# domain's unsafe policy (--init_from its committed snapshot); the two budgets of a domain
# train side by side on Ray (launch/analyses/sweep_safe_limits.py), then are evaluated into
# results/safe_budget_sweep_<domain>_warm.{csv,png}.
#
#   nohup launch/sweep_safe_budgets.sh > runs/behaviour_v2/sweep/budget_queue.log 2>&1 &
#   SPECS="walker:0.4" STEPS=60000 launch/sweep_safe_budgets.sh   # one domain, other budgets
#
# Runs resume from their checkpoints (runs/behaviour_v2/sweep/<domain>_safe_budget<k>_warm),
# or on a fresh clone from the snapshots `launch/train_all_behaviour.sh snapshot` commits.
set -u
cd "$(dirname "$0")/.."
mkdir -p runs/behaviour_v2/sweep
for spec in ${SPECS:-cheetah:0.2,0.3 walker:0.2,0.3 hopper:0.15,0.25}; do
  d=${spec%%:*}; k=${spec#*:}
  .venv/bin/python launch/analyses/sweep_safe_limits.py --domain "$d" --torque_budgets "$k" \
    --steps "${STEPS:-40000}" --num_cpus 2 --tag warm \
    --init_from "rlds_builders/behaviour_policies/v2/${d}_unsafe" \
    --unsafe_policy "rlds_builders/behaviour_policies/${d}_unsafe.npz" \
    > "runs/behaviour_v2/sweep/${d}_budget_warm.log" 2>&1
  echo "$(date -Is) $d budget sweep exit $?"
done
