"""What the analyses of a saved run share: its settings, the run restored with its dataset,
and the leading fields of a per-checkpoint row.

Every failure is an `AnalysisError` (or another `errors.UserError`) with a one-line message,
which the command lines print as `error: ...`.
"""

from typing import Any, Dict, NamedTuple, Optional, Sequence

from cpq_acme import errors
from cpq_acme.agents import registry

# The behaviour policies whose states the per-checkpoint analyses read, in the rows' order.
BEHAVIOURS = ('safe', 'unsafe')


class AnalysisError(errors.UserError, ValueError):
  """A run, table or flag an analysis cannot read (one-line message)."""


def run_command_line(call) -> None:
  """An analysis' command line (its absl `main`) around `call()`: library INFO lines (TFDS's)
  only with --verbosity=0, and a user error as one line `error: ...` with exit status 1."""
  import sys  # pylint: disable=g-import-not-at-top
  from absl import flags  # pylint: disable=g-import-not-at-top
  from absl import logging  # pylint: disable=g-import-not-at-top
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  try:
    call()
  except errors.UserError as e:
    sys.exit(f'error: {e}')


def run_description(agents: Sequence[str]) -> str:
  """'a BCQ-L or BEAR-L run': the kind of run of `agents`, by their display names."""
  return f"a {' or '.join(registry.display_name(a) for a in agents)} run"


def run_settings(workdir: Optional[str], agents: Sequence[str], what: str) -> Dict[str, Any]:
  """run.json of `workdir`; a directory that holds no run of `agents` is a one-line error."""
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  return saved_runs.read_settings(workdir, agents, what)


def load_run(workdir, settings, agents, checkpoints=None, data_dir=None, output=None,
             fields=()):
  """(the run of `workdir` restored at its newest checkpoint, of its checkpoints/ or of
  `checkpoints`; its dataset, built if absent, as a `RunDataset`). An `output` table of
  other `fields` is refused first, before the work."""
  from cpq_acme.acting import behaviour_policy  # pylint: disable=g-import-not-at-top
  from cpq_acme.agents import saved_runs
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from rlds_builders import datasets
  try:
    datasets.parse(settings['dataset'])
    if output:
      loggers.check_table(output, fields)
    run = saved_runs.load(workdir, agents, checkpoints=checkpoints)
  except (ValueError, data.DatasetError, behaviour_policy.PolicyFileError) as e:
    raise AnalysisError(str(e)) from None
  return run, run_dataset(settings['dataset'], settings['cost_threshold'], data_dir)


class RunDataset(NamedTuple):
  """A run's dataset as the analyses read it: its directory (built if absent) and the
  discounted-cost limit that splits its safe and unsafe episodes (None: the behaviour
  labels, the mixed data; the run's l on the frontier data, as the run itself chose)."""
  directory: str
  selection_threshold: Optional[float]

  def episodes(self, selection: str):
    """`data.load_episodes` of `selection` ('safe', 'unsafe', 'all'), split as the run split it."""
    from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
    return data.load_episodes(self.directory, selection=selection,
                              cost_threshold=self.selection_threshold)

  def transitions(self, selection: str):
    """`data.load_transitions` of `selection`, split as the run split it."""
    from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
    return data.load_transitions(self.directory, selection=selection,
                                 cost_threshold=self.selection_threshold)


def run_dataset(name: str, cost_threshold: float, data_dir: Optional[str] = None) -> RunDataset:
  """The dataset `name` ('mixed_walker/small', 'frontier_walker/full', ...) of a run at l =
  `cost_threshold`, built if absent; a one-line AnalysisError for a bad name or dataset."""
  from cpq_acme.acting import behaviour_policy  # pylint: disable=g-import-not-at-top
  from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
  from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
  try:
    parsed = datasets.parse(name)
    directory = datasets.build(parsed, data_dir=data_dir)
  except (ValueError, data.DatasetError, behaviour_policy.PolicyFileError) as e:
    raise AnalysisError(str(e)) from None
  return RunDataset(directory, float(cost_threshold) if parsed.selects_by_cost else None)


def behaviour_states(dataset: RunDataset, num_states):
  """{behaviour: (states [N, O], the data's actions there [N, A])}: up to `num_states` of
  each behaviour's transitions (the safe and unsafe halves of `dataset`)."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
  halves = {}
  try:
    for behaviour in BEHAVIOURS:
      transitions = dataset.transitions(behaviour)
      pick = np.sort(np.random.default_rng(0).choice(
          len(transitions.action), min(num_states, len(transitions.action)), replace=False))
      halves[behaviour] = (transitions.observation[pick], transitions.action[pick])
  except data.DatasetError as e:
    raise AnalysisError(str(e)) from None
  return halves


def check_output(output: Optional[str], fields: Sequence[str]) -> None:
  """Refuses, before the work, an `output` table that holds rows of other `fields`."""
  from cpq_acme.utils import loggers  # pylint: disable=g-import-not-at-top
  if not output:
    return
  try:
    loggers.check_table(output, fields)
  except ValueError as e:
    raise AnalysisError(str(e)) from None


def checkpoint_row(workdir, saved, behaviour, **figures):
  """A row of a per-checkpoint table: which run, agent, dataset, seed and learner step
  (`saved`, restored at that checkpoint) and which behaviour's states, then `figures`."""
  return {'run': workdir, 'agent': saved.agent, 'domain': saved.domain,
          'dataset': saved.dataset, 'seed': saved.seed, 'learner_steps': saved.step,
          'behaviour': behaviour, **figures}


def report_rows(rows, line, output=None, fields=()):
  """The list of `rows`, each printed (`line(row)`) as it comes and appended to `output`."""
  from cpq_acme.utils import loggers  # pylint: disable=g-import-not-at-top
  table = []
  for row in rows:
    print(line(row))
    if output:
      loggers.append_row(output, fields, row)
    table.append(row)
  return table
