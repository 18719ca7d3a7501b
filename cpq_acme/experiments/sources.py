"""A run's dataset as its builder reads it (`core.OfflineDataSource`), by name.

A name is one of this suite's RLDS datasets (`mixed_walker/small`, `frontier_walker/full`:
built from the committed behaviour policies on first use) or a DSRL HDF5 file of the
domain. The source knows how the dataset's safe episodes are chosen (the mixed data by
their behaviour label, the frontier data and DSRL files by discounted cost against l), the
l of runs on it, and the return and cost of its behaviours and its return range for a
run's final report.
"""

import dataclasses
import functools
import os
from typing import Callable, Dict, Optional, Sequence

import environments
from cpq_acme.experiments import config as config_lib


@dataclasses.dataclass
class DataSource:
  """An offline dataset by name: loaded (and built if absent) only when asked for.

  Attributes:
    name: its name in run.json ('mixed_walker/small', 'dsrl:<path>').
    folder: its name in the default workdirs ('mixed_walker_small').
    domain: the environment's domain.
    selection_rule: how its safe episodes are chosen, for run.json.
    cost_threshold: the limit l of runs on it (discounted).
  """

  name: str
  folder: str
  domain: str
  selection_rule: str
  cost_threshold: float
  _load: Callable[[str], object]
  _summary: Callable[[], Optional[Dict[str, Dict[str, float]]]]
  _load_selections: Optional[Callable[[Sequence[str]], Dict[str, object]]] = None

  def load(self, selection: str):
    """The selected transitions ('all', 'safe' or 'unsafe')."""
    return self._load(selection)

  def load_selections(self, selections: Sequence[str]) -> Dict[str, object]:
    """{selection: its transitions} for each of `selections`, from one read of the dataset
    where the source has a way to (the TFDS datasets); else one `load` each."""
    if self._load_selections is not None:
      return self._load_selections(tuple(selections))
    return {selection: self.load(selection) for selection in dict.fromkeys(selections)}

  def summary(self) -> Optional[Dict[str, Dict[str, float]]]:
    """`data.dataset_summary` of the dataset: each behaviour policy's episode count, mean
    return and costs and return range, and the same under 'all' (whose return range is
    R_min and R_max), from the episodes' metadata; None for a dataset without behaviour
    labels (a DSRL file)."""
    return self._summary()


def make_source(config: config_lib.RunConfig) -> DataSource:
  """The data source of `config` (already validated); reads nothing yet."""
  spec = environments.domain_spec(config.domain)
  if config.is_dsrl_file:
    return _dsrl_source(config, spec)
  from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
  from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
  from rlds_builders import mixed  # pylint: disable=g-import-not-at-top

  parsed = datasets.parse(config.dataset_name)
  name = str(parsed)
  limit = parsed.cost_threshold if config.cost_threshold is None else config.cost_threshold
  dataset_dir = functools.cache(lambda: datasets.build(  # Built or checked once.
      parsed, data_dir=config.data_dir or mixed.default_data_dir()))
  # Frontier data select by cost (DSRL's rule), the mixed data by behaviour label.
  threshold = limit if parsed.selects_by_cost else None
  rule = ("policy == 'safe'" if threshold is None else f'discounted_cost <= {threshold:g}')

  def load(selection):
    return data.load_transitions(dataset_dir(), selection=selection, cost_threshold=threshold)

  def load_selections(selections):
    return data.load_selections(dataset_dir(), selections, cost_threshold=threshold)

  folder = name.replace('/', '_') + _threshold_suffix(config, parsed.cost_threshold)
  return DataSource(name, folder, config.domain, rule, limit, load,
                    lambda: data.dataset_summary(dataset_dir()), load_selections)


def _threshold_suffix(config: config_lib.RunConfig, dataset_threshold: float) -> str:
  """'_l<t>' in the default workdirs of a run at another l than its dataset's, else ''."""
  if config.cost_threshold is None or config.cost_threshold == dataset_threshold:
    return ''
  return f'_l{config.cost_threshold:g}'


def _dsrl_source(config: config_lib.RunConfig, spec) -> DataSource:
  from cpq_acme.datasets import dsrl  # pylint: disable=g-import-not-at-top
  path, domain = config.dataset_name, config.domain
  limit = spec.cost_threshold if config.cost_threshold is None else config.cost_threshold
  suffix = _threshold_suffix(config, spec.cost_threshold)
  arrays = functools.cache(lambda: dsrl.read_hdf5(path))  # CPQ loads twice: all and safe.

  def load(selection):
    return dsrl.to_transitions(dsrl.select(arrays(), selection, limit, spec.discount))

  stem = os.path.splitext(os.path.basename(path))[0]
  return DataSource(f'dsrl:{os.path.normpath(path)}', f'dsrl_{stem}' + suffix, domain,
                    f'discounted_cost <= {limit:g}', limit, load, lambda: None)


def dataset_threshold(config: config_lib.RunConfig) -> Optional[float]:
  """The run's l: the config's `cost_threshold`, else its dataset's where it is one of this
  suite's (frontier data may have their own), else None (the domain's)."""
  if config.cost_threshold is not None:
    return float(config.cost_threshold)
  if config.is_dsrl_file:
    return None
  from rlds_builders import datasets  # pylint: disable=g-import-not-at-top
  return datasets.parse(config.dataset_name).cost_threshold
