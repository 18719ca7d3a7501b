"""The Acme-like interfaces: actors, learners, the variable source between them, and the
builder that makes an offline agent's parts.

dm-acme does not install on this stack, so this is the small subset of its design the
suite needs. An actor acts in an environment and pulls parameters from a
`VariableSource` (usually the learner); a learner consumes an iterator of batches; an
agent's builder makes its networks, its learner, the iterator its learner reads (from an
`OfflineDataSource`) and its evaluation policy, so a launcher asks the builder and never
inspects the agent.
"""

import abc
from typing import Any, Callable, Dict, Iterator, List, Mapping, NamedTuple, Optional, Protocol
from typing import Sequence

import dm_env
import numpy as np


class VariableSource(abc.ABC):
  """Something that publishes named parameter sets (Acme's VariableSource)."""

  @abc.abstractmethod
  def get_variables(self, names: Sequence[str]) -> List[Any]:
    """Returns the current value of each named parameter set."""


class Actor(abc.ABC):
  """Acts in an environment; may record what it sees (Acme's Actor)."""

  @abc.abstractmethod
  def select_action(self, observation: np.ndarray) -> np.ndarray:
    """The action for `observation`."""

  @abc.abstractmethod
  def observe_first(self, timestep: dm_env.TimeStep) -> None:
    """Sees the first timestep of an episode."""

  @abc.abstractmethod
  def observe(self, action: np.ndarray, next_timestep: dm_env.TimeStep) -> None:
    """Sees the action taken and the timestep it led to."""

  @abc.abstractmethod
  def update(self, wait: bool = False) -> None:
    """Pulls fresh parameters from the variable source."""


class Learner(VariableSource):
  """Updates parameters from batches (Acme's Learner)."""

  @abc.abstractmethod
  def step(self) -> Dict[str, float]:
    """Runs one jitted call of updates; returns its metrics (as device arrays)."""

  @abc.abstractmethod
  def save(self) -> Any:
    """The full training state (a pytree) for checkpointing."""

  @abc.abstractmethod
  def restore(self, state: Any) -> None:
    """Continues from a state returned by `save`."""


class OfflineDataSource(Protocol):
  """An offline dataset as a builder reads it: its name, its domain, and its transitions
  by selection ('all', 'safe' or 'unsafe'), loaded when asked for."""

  name: str
  domain: str

  def load(self, selection: str) -> Any:
    """The selected transitions (`types.Transition` of numpy arrays)."""

  def load_selections(self, selections: Sequence[str]) -> Dict[str, Any]:
    """{selection: `load(selection)`} for several selections, from one read where the
    source can (a builder that reads two of them asks so)."""


class LearnerInputs(NamedTuple):
  """What a builder's `make_dataset_iterator` gives its learner: the batch iterator, the
  learner's other inputs (passed to `make_learner` as keywords) and, for the run's log,
  how many transitions the iterator draws from and how many the actor clones (0: none)."""

  iterator: Iterator[Any]
  learner_kwargs: Mapping[str, Any]
  num_transitions: int
  num_clone_transitions: int = 0


class OfflineBuilder(abc.ABC):
  """Makes one offline agent's parts from its config and the environment's sizes (Acme's
  builder): `Builder(config, observation_size, action_size)`.

  The builder owns what its learner reads: `make_dataset_iterator` loads its selection of
  the data, holds out what its learner checks on, adds the batches its actor clones, and
  makes the iterator (one seed's, or a seed group's). A subclass says what it reads through
  `data_selection`, `held_out_share` and `clone_selection`; the loading is written once,
  here. `config` must have `batch_size` and `updates_per_call`.
  """

  def __init__(self, config, observation_size: int, action_size: int):
    self.config = config
    self.observation_size = observation_size
    self.action_size = action_size

  @property
  def data_selection(self) -> str:
    """The episodes the learner learns from: 'all', 'safe' or 'unsafe'."""
    return 'all'

  @property
  def held_out_share(self) -> float:
    """The share of the data held out of training, for the learner's own checks."""
    return 0.0

  @property
  def clone_selection(self) -> Optional[str]:
    """A selection the actor behaviour-clones beside the data (its batches zipped in as
    `types.ClonedBatch`), or None."""
    return None

  @property
  def iterator_batch_size(self) -> int:
    """Transitions the learner takes from its iterator per `step()`."""
    return self.config.batch_size * self.config.updates_per_call

  def make_dataset_iterator(self, source: OfflineDataSource, data_seeds: Sequence[int],
                            start: int = 0) -> LearnerInputs:
    """The learner's inputs from `source`: batches drawn with each of `data_seeds` (one
    seed: batches [B, ...]; several, a seed group's: [S, B, ...]) from batch `start` on
    (a resumed run's)."""
    from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
    return data.learner_inputs(
        source, self.data_selection, self.iterator_batch_size, data_seeds, start,
        self.observation_size, self.action_size, held_out_share=self.held_out_share,
        clone_selection=self.clone_selection)

  @abc.abstractmethod
  def make_learner(self, iterator: Optional[Iterator[Any]], key, **learner_kwargs) -> Learner:
    """The learner reading `iterator` (None in a seed group, which feeds it), seeded by
    `key`, with the `learner_kwargs` of `make_dataset_iterator`."""

  @abc.abstractmethod
  def make_evaluation_policy(self) -> Callable[..., Any]:
    """policy(params, key, obs [B, O]) -> actions [B, A], as the evaluators call it."""
