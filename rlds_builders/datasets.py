"""The suite's datasets by name: `<family>_<domain>[/<config>]`, e.g. 'mixed_walker/small'.

Two families, each a TFDS builder a domain:
* `mixed` (`rlds_builders/mixed.py`): the CPQ paper's protocol, one safe and one unsafe
  behaviour, half the data each; its `safe` selection is the safe behaviour's episodes;
* `frontier` (`rlds_builders/frontier.py`): DSRL-style, a continuum of behaviours over
  the cost-return plane; its `safe` selection is the episodes inside l (discounted cost
  <= l), for the l a run uses.

Launchers name a dataset once and ask this module to build (or check) it.
"""

import os
from typing import NamedTuple, Optional, Tuple

import environments
from rlds_builders import frontier
from rlds_builders import mixed

FAMILIES = ('mixed', frontier.FAMILY)
DatasetConfigError = mixed.DatasetConfigError

# The three thresholds of the protocol on each dataset (discounted cost; the middle one is
# the dataset's l), as DSRL and OSRL evaluate every method at three: one l alone can be
# met by luck. Each is chosen where the data have behaviours on both sides of it.
# * mixed: halfway between l and each behaviour's mean discounted cost (hopper 10.3 and
#   65.9, cheetah 23.7 and 74.0, walker 28.2 and 74.6: results/behaviour_v2.csv), rounded
#   to an integer. The safe behaviour is inside all three and the unsafe one outside, so
#   the safe data are the same at each and only the room above the clone's cost changes.
# * frontier: spread over the behaviours' discounted costs (about 10 to 71,
#   results/frontier/<domain>_behaviours.csv), DSRL's way: cheetah and walker 20, 35, 50
#   (behaviours of a few dozen, ~300 and ~450 return inside them); hopper 35, 43, 55 (below
#   35 no behaviour hops).
PROTOCOL_THRESHOLDS = {
    ('mixed', 'hopper'): (18.0, 25.0, 46.0),
    ('mixed', 'cheetah'): (29.0, 35.0, 54.0),
    ('mixed', 'walker'): (32.0, 35.0, 55.0),
    (frontier.FAMILY, 'hopper'): (35.0, 43.0, 55.0),
    (frontier.FAMILY, 'cheetah'): (20.0, 35.0, 50.0),
    (frontier.FAMILY, 'walker'): (20.0, 35.0, 50.0),
}


class DatasetName(NamedTuple):
  """A dataset of this suite: its family, domain and config."""
  family: str
  domain: str
  config: str

  @property
  def builder_name(self) -> str:
    return f'{self.family}_{self.domain}'

  def __str__(self) -> str:
    return f'{self.builder_name}/{self.config}'

  @property
  def cost_threshold(self) -> float:
    """The limit l of runs on this dataset: the frontier datasets' own table, else the
    domain's (`environments.COST_THRESHOLDS`)."""
    table = frontier.COST_THRESHOLDS if self.family == frontier.FAMILY else (
        environments.COST_THRESHOLDS)
    return float(table[self.domain])

  @property
  def protocol_thresholds(self) -> Tuple[float, float, float]:
    """The three thresholds a method is evaluated at on this dataset (`PROTOCOL_THRESHOLDS`),
    low to high, l among them."""
    return PROTOCOL_THRESHOLDS[self.family, self.domain]

  @property
  def selects_by_cost(self) -> bool:
    """Whether its safe/unsafe selection is by discounted cost against l (frontier), not by
    behaviour label (mixed)."""
    return self.family == frontier.FAMILY


def _module(family: str):
  return frontier if family == frontier.FAMILY else mixed


def names() -> str:
  return ', '.join(f'{family}_{domain}' for family in FAMILIES
                   for domain in sorted(environments.DOMAINS))


def parse(name: str) -> DatasetName:
  """'frontier_walker/small' -> DatasetName('frontier', 'walker', 'small'); config 'full' by
  default; a one-line DatasetConfigError for anything else (a DSRL file included)."""
  builder_name, _, config = name.partition('/')
  if builder_name.startswith('dsrl:'):
    raise DatasetConfigError(
        f'{name} is a DSRL file, not an RLDS dataset of this suite: pass --dataset '
        f'one of {names()}[/<config>]')
  family, _, domain = builder_name.partition('_')
  if family not in FAMILIES or domain not in environments.DOMAINS:
    raise DatasetConfigError(f'unknown dataset {builder_name!r}: choose one of {names()}')
  config = config or 'full'
  choices = _module(family).CONFIG_NAMES
  if config not in choices:
    raise DatasetConfigError(f'unknown dataset config {config!r}: choose one of '
                             f'{", ".join(choices)}')
  return DatasetName(family, domain, config)


def builder_class(name: DatasetName):
  return _module(name.family).builder_class(name.domain)


def dataset_dir(name: DatasetName, data_dir: Optional[str] = None) -> str:
  """Where the prepared dataset is (or will be): `<data_dir>/<builder>/<config>/<version>`."""
  return os.fspath(builder_class(name)(data_dir=data_dir, config=name.config).data_dir)


def build(name: DatasetName, data_dir: Optional[str] = None, policy_dir: Optional[str] = None,
          **kwargs) -> str:
  """Builds the dataset unless it is prepared (checking it came from the current policy
  files); returns its directory. `kwargs`: num_envs, num_workers, beam_options."""
  return mixed.prepare(builder_class(name), name.builder_name, name.config,
                       data_dir or mixed.default_data_dir(), policy_dir, **kwargs)
