#!/usr/bin/env bash
# CPQ's grid search, as the paper's section 4.6, on one domain's full mixed data:
# one field at a time around the default (launch/sweep.py --grid_design axes), each
# variant 2 seeds x 50k learner updates (CVAE and cloning 10k, critic warm-up 5k, policy
# 35k), 10 episodes every 5000, with BC-Safe at the same budget as the reference:
#   the detector's quantile   ood_quantile     0.9 | (0.95) | 0.99
#   the penalty target        ood_cost_target  1.5 | (3)
#   the anchor (new actor)    actor_bc_weight  0.03 | (0.1) | 0.3
#   critics in the CVAE phase pretrain_critics (false) | true
# Figures and tables: results/grid/sweep_<domain>.{png,csv}; each finished run's logs in
# results/grid/<domain>/<run>/ (commit them: a later call, on a fresh clone too, skips
# those runs). Two runs at a time on this 2-core machine, ~47 min a pair: ~3 h a domain here.
#
#   nohup launch/grid_cpq.sh walker > runs/grid_walker.log 2>&1 &
#   SEEDS=0,1,2 STEPS=100000 launch/grid_cpq.sh cheetah --num_cpus 4
#   GRID='cpq:actor_bc_weight=0.03,ood_quantile=0.99' launch/grid_cpq.sh hopper   # fewer variants
set -eu
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} TF_CPP_MIN_LOG_LEVEL=${TF_CPP_MIN_LOG_LEVEL:-2}
domain=${1:-walker}
shift || true
exec "${PY:-.venv/bin/python}" launch/sweep.py --agents cpq,bc_safe --domains "$domain" \
  --seeds "${SEEDS:-0,1}" --steps "${STEPS:-50000}" --eval_every 5000 --eval_episodes 10 \
  --log_every 1000 --config cpq:cvae_steps=10000 --grid_design axes \
  --grid "${GRID:-cpq:ood_quantile=0.9|0.99,ood_cost_target=1.5,actor_bc_weight=0.03|0.3,pretrain_critics=true}" \
  --root runs/grid --results results/grid "$@"
