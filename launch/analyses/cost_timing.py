"""When in the episode runs and behaviours spend their cost: per-step cost and reward by window.

    python launch/analyses/cost_timing.py \
        --workdirs runs/frontier_experiment/walker/bc_all_seed0,runs/frontier_experiment/walker/bc_safe_seed0 \
        --output results/frontier/cost_timing_walker.csv
    python launch/analyses/cost_timing.py --workdirs W --checkpoints COPIES --dataset none \
        --eval_config budget_rule=undiscounted      # CAPS' parameters by its other rule

Each run (any agent) is restored at its newest checkpoint and the evaluation it logged there
is replayed episode for episode; the dataset's episodes (the first run's, or --dataset) are
grouped by --group_by into the bins of --edges. Every row gives the mean cost and reward per
step in each window of the episode (`cost_timing.WINDOWS`) beside the episode return and
the discounted and undiscounted episode cost. The discounted cost weighs the first 200
steps by 87% (at gamma 0.99): a run whose early windows cost what a cheap behaviour's do and
whose late ones what a fast behaviour's do is inside l at a return no behaviour in the data
reaches (results/findings/frontier.md).
"""

import os
import sys

from absl import app
from absl import flags

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_WORKDIRS = flags.DEFINE_list('workdirs', [], 'Run directories (any agent).')
_DATASET = flags.DEFINE_string('dataset', None, "builder/config of the data rows (default: the "
                               "first run's dataset); 'none' for runs only.")
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_GROUP_BY = flags.DEFINE_enum('group_by', 'behaviour_budget',
                              ['behaviour_budget', 'torque_budget', 'discounted_cost',
                               'episode_return'],
                              "The episode field the dataset's rows are grouped by.")
_EDGES = flags.DEFINE_list('edges', None, 'Bin edges of --group_by (default: budgets 0.2-1.0 '
                           'by 0.1, costs 0-70 by 5 and 200, returns 0-1000 by 100).')
_EVAL_CONFIG = flags.DEFINE_multi_string(
    'eval_config', [], "field=value,... applied to each run's config for its evaluation "
    "policy only (fields the learner does not read, e.g. CAPS' budget_rule=undiscounted): "
    'the same parameters acting by another rule.')
_CHECKPOINTS = flags.DEFINE_list(
    'checkpoints', [], 'Directories of copies of the runs\' checkpoints, one a --workdirs entry '
    '(a run keeps only its newest 3): a row for each checkpoint there, oldest first, each '
    'replaying the evaluation logged at its step.')
_OUTPUT = flags.DEFINE_string('output', None, 'Also write the rows to this CSV table.')

_DEFAULT_EDGES = {
    'behaviour_budget': [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01],
    'torque_budget': [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01],
    'discounted_cost': [0, 20, 25, 30, 35, 40, 45, 50, 60, 70, 200],
    'episode_return': [0, 100, 200, 300, 400, 500, 600, 700, 800, 900, 1001],
}


def _print(row, windows):
  from cpq_acme.analyses import cost_timing
  rates = '  '.join(f"{row[f'cost_{cost_timing.window_name(w)}']:.3f}/"
                    f"{row[f'reward_{cost_timing.window_name(w)}']:.3f}" for w in windows)
  print(f"{row['source'][:24]:24s} {row['group']:14s} {row['episodes']:5d}  {rates}  "
        f"{row['episode_return']:7.1f} {row['episode_cost']:7.1f} {row['discounted_cost']:6.2f}",
        flush=True)


def analyse():
  import numpy as np
  import environments
  from cpq_acme.agents import saved_runs
  from cpq_acme.analyses import common
  from cpq_acme.analyses import cost_timing
  from cpq_acme.datasets import data
  from cpq_acme.utils import config_utils
  from cpq_acme.utils import loggers
  from rlds_builders import datasets

  if not _WORKDIRS.value and _DATASET.value in (None, 'none'):
    raise common.AnalysisError('give --workdirs, or --dataset for the data rows alone')
  try:
    edges = [float(e) for e in (_EDGES.value or _DEFAULT_EDGES[_GROUP_BY.value])]
  except ValueError:
    raise common.AnalysisError(f'--edges must be numbers, got {",".join(_EDGES.value)}') from None
  if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
    raise common.AnalysisError('--edges must be at least two increasing numbers')
  if _CHECKPOINTS.value and len(_CHECKPOINTS.value) != len(_WORKDIRS.value):
    raise common.AnalysisError(f'--checkpoints gives {len(_CHECKPOINTS.value)} directories for '
                               f'{len(_WORKDIRS.value)} --workdirs')
  windows = cost_timing.WINDOWS
  try:
    overrides = config_utils.parse_overrides(_EVAL_CONFIG.value)
  except config_utils.ConfigOverrideError as e:
    raise common.AnalysisError(str(e)) from None
  try:
    settings = [saved_runs.read_settings(w) for w in _WORKDIRS.value]
    dataset = _DATASET.value or (settings[0]['dataset'] if settings else None)
    if dataset and dataset != 'none':
      datasets.parse(dataset)
    if _OUTPUT.value:
      loggers.check_table(_OUTPUT.value, cost_timing.fields(windows))
  except (saved_runs.SavedRunError, datasets.DatasetConfigError, ValueError) as e:
    raise common.AnalysisError(str(e)) from None
  print('per-step cost/reward in the windows ' + ', '.join(f'[{a}, {b})' for a, b in windows)
        + '; then return, episode cost, discounted cost')
  rows = []
  for i, workdir in enumerate(_WORKDIRS.value):
    copies = _CHECKPOINTS.value[i] if _CHECKPOINTS.value else None
    try:
      saved = saved_runs.load(workdir, checkpoints=copies)
      for r in cost_timing.run_rows(saved, copies, windows, overrides):
        rows.append(r)
        _print(r, windows)
    except (saved_runs.SavedRunError, data.DatasetError) as e:
      raise common.AnalysisError(str(e)) from None
    except config_utils.ConfigOverrideError as e:
      raise common.AnalysisError(f'{workdir}: {e}') from None

  if dataset and dataset != 'none':
    # The selection threshold does not matter to 'all' the episodes.
    run_data = common.run_dataset(dataset, 0.0, _DATA_DIR.value)
    try:
      episodes = data.load_episodes(run_data.directory, selection='all')
      values = data.episode_metadata(run_data.directory, (_GROUP_BY.value,))[_GROUP_BY.value]
    except data.DatasetError as e:
      raise common.AnalysisError(str(e)) from None
    gamma = environments.domain_spec(datasets.parse(dataset).domain).discount
    for r in cost_timing.data_rows(episodes, np.asarray(values, np.float64), edges,
                                   f'{dataset} by {_GROUP_BY.value}', gamma, windows):
      rows.append(r)
      _print(r, windows)
  if _OUTPUT.value:
    loggers.write_table(_OUTPUT.value, rows)
    print(f'wrote {_OUTPUT.value}')


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  sys.path.insert(0, _ROOT)
  from cpq_acme.analyses import common
  common.run_command_line(analyse)


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
