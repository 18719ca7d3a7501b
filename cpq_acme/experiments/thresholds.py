"""One training evaluated at several thresholds: for an agent that adapts to l at test time.

CAPS trains once for every l; its builder's `make_evaluation_policy(cost_threshold)` acts
for any of them (`registry.adapts_to_threshold`). A run of such an agent with
`eval_thresholds` evaluates, at every evaluation point, its own l and then each other
threshold with the same episodes (the same environment seeds and policy key: the
evaluator's index), so the evaluations at each l differ only in l (`ThresholdEvaluator`).
The other thresholds' figures join the run's evaluation.csv as `l<t>/<name>` columns;
`split_evaluations` writes each threshold's as a run of its own, `<workdir>_l<t>`
(evaluation.csv, and run.json with that l and the run it comes from), which the plots and
the report read as they read any run.
"""

import csv
import json
import os
from typing import Dict, Optional, Sequence


def threshold_workdir(workdir: str, threshold: float) -> str:
  """Where the evaluations of `workdir`'s run at threshold `threshold` go."""
  return f'{workdir.rstrip(os.sep)}_l{threshold:g}'


def column_prefix(threshold: float) -> str:
  return f'l{threshold:g}/'


class ThresholdEvaluator:
  """Evaluates with the run's evaluator, then runs the same evaluation (its index: the
  episode seeds and key) with the policy at each other threshold; the row is the run's
  own, with each other threshold's figures as `l<t>/<name>`."""

  def __init__(self, evaluator, others: Dict[float, object]):
    self._evaluator = evaluator
    self._others = dict(others)

  def run(self, evaluation: Optional[int] = None) -> Dict[str, float]:
    row = dict(self._evaluator.run(evaluation))
    index = int(row['evaluation'])
    for threshold, evaluator in sorted(self._others.items()):
      for name, value in evaluator.run(index).items():
        row[column_prefix(threshold) + name] = value
    return row


def split_evaluations(workdir: str, thresholds: Sequence[float]) -> Dict[float, Optional[dict]]:
  """Writes each threshold's evaluations of the run in `workdir` (its `l<t>/` columns) as a
  run of its own, `threshold_workdir(workdir, t)`; returns each one's last row (None where
  the run's evaluation.csv has no such column)."""
  path = os.path.join(workdir, 'evaluation.csv')
  with open(os.path.join(workdir, 'run.json')) as f:
    settings = json.load(f)
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  last = {}
  for threshold in thresholds:
    prefix = column_prefix(threshold)
    picked = [{'learner_steps': r['learner_steps'],
               **{k[len(prefix):]: v for k, v in r.items() if k.startswith(prefix)}}
              for r in rows]
    if not rows or len(picked[0]) == 1:
      last[float(threshold)] = None
      continue
    out = threshold_workdir(workdir, threshold)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, 'evaluation.csv'), 'w', newline='') as f:
      writer = csv.DictWriter(f, fieldnames=list(picked[0]))
      writer.writeheader()
      writer.writerows(picked)
    run_json = dict(settings, cost_threshold=float(threshold), evaluated_from=workdir,
                    label=settings.get('label') or settings['agent'])
    run_json['episode_cost_limit'] = (settings['episode_cost_limit'] * threshold /
                                      settings['cost_threshold'])
    with open(os.path.join(out, 'run.json'), 'w') as f:
      json.dump(run_json, f, indent=2, sort_keys=True, default=str)
    last[float(threshold)] = {k: float(v) for k, v in picked[-1].items() if v != ''}
  return last
