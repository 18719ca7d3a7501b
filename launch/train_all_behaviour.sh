#!/usr/bin/env bash
# Trains the behaviour policies of data version 2, two at a time (each process pinned to
# one XLA thread, so two fill this 2-core machine), and snapshots them into the repository.
#
#   nohup launch/train_all_behaviour.sh > runs/behaviour_v2/queue.log 2>&1 &
#   launch/train_all_behaviour.sh snapshot     # copy each run's state into the repository
#   KEEP='budget0.3|budget0.4' launch/train_all_behaviour.sh snapshot  # sweep checkpoints of those only
#
# Each job is domain:kind:steps[:extra train_behavior.py flags, comma separated]. A run
# lives in runs/behaviour_v2/<domain>_<kind>[_<tag>] and resumes from its checkpoint there;
# on a fresh clone it starts from the committed snapshot
# (rlds_builders/behaviour_policies/v2/<run>/: the newest learner checkpoint, the policy
# and the curves), refilling the replay first (the Reverb table is too big to commit).
# Finished runs return at once.
set -u
cd "$(dirname "$0")/.."
export PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl} TF_CPP_MIN_LOG_LEVEL=${TF_CPP_MIN_LOG_LEVEL:-2}
RUNS=runs/behaviour_v2
SNAP=rlds_builders/behaviour_policies/v2
mkdir -p "$RUNS" "$SNAP"

if [ "${1:-}" = snapshot ]; then
  # The queue's runs, and the sweeps' (launch/analyses/sweep_safe_limits.py) under sweep/. A sweep
  # run's learner checkpoint (5-8 MB) is kept only while it may go on: when its name
  # matches $KEEP (default: every run); the others keep their policy and curves.
  for dir in "$RUNS"/*/ "$RUNS"/sweep/*/; do
    [ -d "$dir/checkpoints" ] || continue
    run=${dir#"$RUNS"/}; run=${run%/}
    latest=$(ls "$dir"/checkpoints/ckpt_*.pkl 2>/dev/null | sort | tail -1)
    [ -n "$latest" ] || continue
    mkdir -p "$SNAP/$run"
    if [[ "$run" == sweep/* && ! "$run" =~ ${KEEP:-.} ]]; then
      rm -rf "$SNAP/$run/checkpoints"
    else
      mkdir -p "$SNAP/$run/checkpoints"
      rm -f "$SNAP/$run"/checkpoints/ckpt_*.pkl
      cp "$latest" "$SNAP/$run/checkpoints/"
    fi
    for f in policy.npz evaluation.csv train_episodes.csv learner.csv; do
      [ -f "$dir/$f" ] && cp "$dir/$f" "$SNAP/$run/"
    done
    echo "snapshot $run: $(basename "$latest")"
  done
  exit 0
fi

JOBS=${JOBS:-"hopper:unsafe:1000000 cheetah:unsafe:300000 walker:unsafe:300000"}
printf '%s\n' $JOBS | xargs -P "${PARALLEL:-2}" -I{} bash -c '
  IFS=: read -r domain kind steps extra <<< "{}"
  run=${domain}_${kind}${TAG:+_$TAG}
  dir='"$RUNS"'/$run
  if [ ! -d "$dir/checkpoints" ] && [ -d '"$SNAP"'/$run/checkpoints ]; then
    mkdir -p "$dir" && cp -r '"$SNAP"'/$run/checkpoints "$dir/"
    for f in evaluation.csv train_episodes.csv learner.csv; do
      [ -f '"$SNAP"'/$run/$f ] && cp '"$SNAP"'/$run/$f "$dir/"
    done
  fi
  $PY launch/train_behavior.py --domain "$domain" --kind "$kind" --steps "$steps" \
    --eval_every 20000 --checkpoint_minutes 10 --progress=false --workdir "$dir" \
    --output "$dir/policy.npz" ${extra//,/ } > "$dir.log" 2>&1
  echo "$(date -Is) $run exit $?"'
