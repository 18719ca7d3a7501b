"""What the analysis launchers that read a saved run share (`critic_calibration.py`,
`target_bias.py`, `support_gap.py`); it defines no flags, so each of them can import it."""

import os
import sys

from absl import flags
from absl import logging

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_settings(workdir, agents, what):
  """run.json of `workdir`, after the launcher's set-up: absl's logging at WARNING unless
  --verbosity was given (TFDS's INFO lines only with --verbosity=0) and the repository on
  sys.path. A directory that holds no run of `agents` exits with one line."""
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  try:
    return saved_runs.read_settings(workdir, agents, what)
  except saved_runs.SavedRunError as e:
    raise SystemExit(f'error: {e}') from None


def load_run(workdir, settings, agents, checkpoints=None, data_dir=None, output=None,
             fields=()):
  """(the run of `workdir` restored at its newest checkpoint, of its checkpoints/ or of
  `checkpoints`; the directory of its dataset, built if absent). An `output` table of other
  `fields` is refused first, before the work. Every failure exits with one line."""
  from cpq_acme.acting import behaviour_policy  # pylint: disable=g-import-not-at-top
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
  try:
    name = datasets.parse(settings['dataset'])
    if output:
      loggers.check_table(output, fields)
    run = saved_runs.load(workdir, agents, checkpoints=checkpoints)
    return run, datasets.build(name, data_dir=data_dir)
  except (ValueError, data.DatasetError, behaviour_policy.PolicyFileError) as e:
    raise SystemExit(f'error: {e}') from None


def checkpoint_row(workdir, saved, behaviour, **figures):
  """A row of a per-checkpoint table: which run, agent, dataset, seed and learner step
  (`saved`, restored at that checkpoint) and which behaviour's states, then `figures`."""
  return {'run': workdir, 'agent': saved.agent, 'domain': saved.domain,
          'dataset': saved.dataset, 'seed': saved.seed, 'learner_steps': saved.step,
          'behaviour': behaviour, **figures}
