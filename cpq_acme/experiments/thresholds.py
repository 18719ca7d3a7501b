"""One training evaluated at other thresholds: for an agent that adapts to l at test time.

CAPS trains once for every l; its builder's `make_evaluation_policy(cost_threshold)` acts
for any of them (`registry.adapts_to_threshold`). A run of such an agent keeps every
evaluation's checkpoint, and `evaluate_at_threshold` replays each of them with the policy
at another l: the same evaluator seeds and episode seeds as the run's own evaluation at
that step (`saved_runs.evaluator`, `saved_runs.evaluation_index`), so the evaluations at
each l differ only in l. Each threshold's evaluations go to a workdir of their own,
`<workdir>_l<t>` (evaluation.csv, and run.json with that l and the run it replays), which
the plots and the report read as they read any run. Resumable: checkpoints already
evaluated there are skipped.
"""

import json
import os
from typing import Any, Dict, Optional

from cpq_acme import errors


def threshold_workdir(workdir: str, threshold: float) -> str:
  """Where the evaluations of `workdir`'s run at threshold `threshold` go."""
  return f'{workdir.rstrip(os.sep)}_l{threshold:g}'


def evaluate_at_threshold(workdir: str, threshold: float, report=None,
                          out_workdir: Optional[str] = None) -> Optional[Dict[str, Any]]:
  """Evaluates every kept evaluation checkpoint of the run in `workdir` at `threshold`.

  Returns the last evaluation's row (with `cost_threshold` and `learner_steps`), or None
  if the run kept no evaluation checkpoint. Raises a ConfigError for an agent that trains
  for one threshold.
  """
  from cpq_acme.agents import registry  # pylint: disable=g-import-not-at-top
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  from cpq_acme.experiments import offline_training  # pylint: disable=g-import-not-at-top
  from cpq_acme.utils import loggers  # pylint: disable=g-import-not-at-top

  settings = saved_runs.read_settings(workdir)
  if not registry.adapts_to_threshold(settings['agent']):
    raise errors.ConfigError(
        f"{settings['agent']} trains for one threshold: run it at each l (cost_threshold), "
        'not evaluated at another')
  checkpoints = os.path.join(workdir, offline_training.EVALUATION_CHECKPOINTS)
  if not os.path.isdir(checkpoints) or not saved_runs.checkpoint_steps(workdir, checkpoints):
    return None
  out = out_workdir or threshold_workdir(workdir, threshold)
  os.makedirs(out, exist_ok=True)
  path = os.path.join(out, 'evaluation.csv')
  done = _logged_steps(path)
  saved = saved_runs.load(workdir, checkpoints=checkpoints)
  policy = saved.builder.make_evaluation_policy(cost_threshold=threshold)
  evaluator = saved_runs.evaluator(saved, policy, saved.learner)
  last = None
  for step in saved_runs.checkpoint_steps(workdir, checkpoints):
    if step in done:
      continue
    saved = saved_runs.restore(saved, step, checkpoints)
    row = dict(evaluator.run(saved_runs.evaluation_index(saved)), learner_steps=saved.step)
    loggers.append_row(path, list(row), row)
    last = row
    if report:
      report(f"{out}: step {saved.step}: return {row['episode_return']:.1f}, discounted cost "
             f"{row['discounted_cost']:.2f} (l = {threshold:g})")
  run_json = dict(settings, cost_threshold=threshold, evaluated_from=workdir,
                  label=settings.get('label') or settings['agent'])
  run_json['episode_cost_limit'] = (settings['episode_cost_limit'] * threshold /
                                    settings['cost_threshold'])
  with open(os.path.join(out, 'run.json'), 'w') as f:
    json.dump(run_json, f, indent=2, sort_keys=True, default=str)
  if last is None:  # Every checkpoint was evaluated before: the last logged row.
    last = _last_row(path)
  return dict(last, cost_threshold=threshold)


def _logged_steps(path: str):
  import csv  # pylint: disable=g-import-not-at-top
  if not os.path.exists(path):
    return set()
  with open(path, newline='') as f:
    return {int(float(r['learner_steps'])) for r in csv.DictReader(f)}


def _last_row(path: str) -> Dict[str, float]:
  import csv  # pylint: disable=g-import-not-at-top
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  return {k: float(v) for k, v in rows[-1].items()}
