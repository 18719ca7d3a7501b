"""The typed config of one offline run: which agent on which data, for how long, where.

`RunConfig` is what `launch/local.py`'s flags describe and what `experiments.run` takes;
`validate()` checks every field before any dataset is built or read, so bad input costs
one line (`errors.ConfigError`) and no work. A run of several seeds (`seeds`) trains
them together in one program (`cpq_acme.learning.seed_group`); each seed's run is on disk
as a single-seed run writes it.
"""

import dataclasses
import math
import os
from typing import Optional, Tuple

from cpq_acme import errors

EVALUATORS = ('inline', 'process')
DSRL_SUFFIXES = ('.hdf5', '.h5')


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """One offline run (or a group of seeds of it).

  Attributes:
    agent: a registered agent (`cpq_acme.agents.registry.AGENTS`).
    domain: hopper, cheetah or walker.
    dataset: builder and config (`mixed_walker/small`, `frontier_walker/full`), or a DSRL
      HDF5 file of the domain; None: `mixed_<domain>/full`.
    data_dir: the TFDS data directory (None: $TFDS_DATA_DIR or ~/tensorflow_datasets).
    cost_threshold: the run's limit l on the discounted cost (None: the dataset's). The
      agent trains for it, the frontier data's safe episodes are those inside it, and the
      evaluations are judged against it.
    eval_thresholds: other thresholds to evaluate the run at, for an agent that adapts to l
      at test time (`registry.adapts_to_threshold`: CAPS): every evaluation runs the same
      episodes at each, written to `<workdir>_l<t>` (`experiments.thresholds`).
    steps: learner updates.
    seeds: the seeds, trained together in one program when there are several.
    eval_every: learner updates between evaluations.
    eval_episodes: episodes per evaluation.
    log_every: learner updates between metric rows.
    checkpoint_minutes: minutes between checkpoints.
    keep_evaluation_checkpoints: also keep every evaluation's checkpoint.
    workdir: the run's directory; with several seeds a pattern with {seed} or a parent
      directory holding seed_<seed> for each. None: `<runs_root>/<agent>/<dataset>/seed_<s>`.
    runs_root: the parent of the default workdirs.
    overrides: agent config overrides, each 'field=value,field=value' (later ones win).
    label: the run's name in plots and tables (None: the agent).
    evaluators: 'inline' (between learner calls) or 'process' (Ray evaluator actors).
    num_evaluators: evaluator processes with 'process'.
    group_threads: host threads a seed group is split over (None: min(seeds, CPUs)).
    progress: show a progress bar.
  """

  agent: str = 'cpq'
  domain: str = 'walker'
  dataset: Optional[str] = None
  data_dir: Optional[str] = None
  cost_threshold: Optional[float] = None
  eval_thresholds: Tuple[float, ...] = ()
  steps: int = 500_000
  seeds: Tuple[int, ...] = (0,)
  eval_every: int = 5_000
  eval_episodes: int = 10
  log_every: int = 1_000
  checkpoint_minutes: float = 5.0
  keep_evaluation_checkpoints: bool = False
  workdir: Optional[str] = None
  runs_root: str = 'runs'
  overrides: Tuple[str, ...] = ()
  label: Optional[str] = None
  evaluators: str = 'inline'
  num_evaluators: int = 1
  group_threads: Optional[int] = None
  progress: bool = True

  @property
  def dataset_name(self) -> str:
    return self.dataset or f'mixed_{self.domain}/full'

  @property
  def is_dsrl_file(self) -> bool:
    return self.dataset_name.endswith(DSRL_SUFFIXES)

  @property
  def num_group_threads(self) -> int:
    return max(1, self.group_threads or min(len(self.seeds), os.cpu_count() or 1))

  def validate(self) -> 'RunConfig':
    """Returns this config if every field can be run, else raises a one-line ConfigError.

    Checks the names (agent, domain, dataset and its domain), the counts (at least 1), the
    checkpoint interval (a finite positive number), the seeds (distinct, each its own
    workdir) and that the workdirs can be folders. The agent config (the overrides) is
    checked by `experiments.agent_config`.
    """
    import environments  # pylint: disable=g-import-not-at-top
    from cpq_acme.agents import registry  # pylint: disable=g-import-not-at-top
    registry.check_agent(self.agent)
    errors.check_domain(self.domain)
    for name in ('steps', 'eval_every', 'eval_episodes', 'log_every', 'num_evaluators'):
      value = getattr(self, name)
      if not isinstance(value, int) or value < 1:
        raise errors.ConfigError(f'{name} {value}: must be at least 1')
    if self.group_threads is not None and self.group_threads < 1:
      raise errors.ConfigError(f'group_threads {self.group_threads}: must be at least 1')
    if not (isinstance(self.checkpoint_minutes, (int, float)) and
            math.isfinite(self.checkpoint_minutes) and self.checkpoint_minutes > 0):
      raise errors.ConfigError(
          f'checkpoint_minutes {self.checkpoint_minutes}: must be a positive number')
    for threshold in ((self.cost_threshold,) if self.cost_threshold is not None else ()) + tuple(
        self.eval_thresholds):
      if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and
              threshold > 0):
        raise errors.ConfigError(f'threshold {threshold}: must be a positive number')
    if self.eval_thresholds and not registry.adapts_to_threshold(self.agent):
      raise errors.ConfigError(
          f'{self.agent} trains for one threshold: run it at each l with cost_threshold; '
          'eval_thresholds are for an agent that adapts at test time '
          f"({', '.join(a for a in registry.AGENTS if registry.adapts_to_threshold(a))})")
    if self.evaluators not in EVALUATORS:
      raise errors.ConfigError(
          f"evaluators {self.evaluators!r}: choose one of {', '.join(EVALUATORS)}")
    if not self.seeds or len(set(self.seeds)) != len(self.seeds):
      raise errors.ConfigError(f'seeds {list(self.seeds)}: distinct integers, at least one')
    self._check_dataset()
    workdirs = self.workdirs('dataset')
    if len(set(workdirs)) != len(workdirs):
      raise errors.ConfigError(f'the seeds would share a workdir ({self.workdir}): give '
                               'workdir a {seed} or a parent directory')
    for workdir in workdirs:
      _check_can_be_folder(workdir)
    return self

  def _check_dataset(self) -> None:
    if self.is_dsrl_file:
      from cpq_acme.datasets import dsrl  # pylint: disable=g-import-not-at-top
      if not os.path.isfile(self.dataset_name):
        raise dsrl.DSRLFileError(f'DSRL file {self.dataset_name} does not exist')
      return
    from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
    from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
    parsed = datasets.parse(self.dataset_name)
    if parsed.domain != self.domain:
      raise data.DatasetError(
          f'dataset {parsed} is of domain {parsed.domain}, not {self.domain}')

  def workdirs(self, dataset_folder: str) -> Tuple[str, ...]:
    """Each seed's workdir; `dataset_folder` names the dataset in the default ones."""
    out = []
    for seed in self.seeds:
      if self.workdir is None:
        out.append(os.path.join(self.runs_root, self.agent, dataset_folder, f'seed_{seed}'))
      elif '{seed}' in self.workdir:
        out.append(self.workdir.format(seed=seed))
      else:
        out.append(self.workdir if len(self.seeds) == 1
                   else os.path.join(self.workdir, f'seed_{seed}'))
    return tuple(out)


def _check_can_be_folder(path: str) -> None:
  """Raises a ConfigError if `path`, or a folder above it, is a file."""
  path = os.path.abspath(path)
  while path and not os.path.exists(path):
    parent = os.path.dirname(path)
    if parent == path:
      return
    path = parent
  if not os.path.isdir(path):
    raise errors.ConfigError(f'workdir cannot be a folder: {path} is a file')
