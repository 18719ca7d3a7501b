"""An adder that writes (s, a, r, c, discount, s') transitions into a Reverb table."""

import dm_env
import numpy as np

from cpq_acme import replay
from cpq_acme import types


def transition_from_timesteps(observation, action, next_timestep: dm_env.TimeStep) -> types.Transition:
  """The transition from `observation` under `action` to `next_timestep` (cost kept)."""
  reward = next_timestep.reward
  return types.Transition(
      observation=np.asarray(observation, np.float32),
      action=np.asarray(action, np.float32),
      reward=np.float32(reward['reward']),
      cost=np.float32(reward['cost']),
      discount=np.float32(next_timestep.discount),
      next_observation=np.asarray(next_timestep.observation, np.float32),
  )


class ReverbTransitionAdder:
  """Writes one Reverb item per environment step: the packed `types.Transition`.

  Two ways in: `add_first` / `add` for one environment (Acme's adder interface, used with
  an `EnvironmentLoop`), and `add_batch` for the transitions of many environments stepped
  in lock-step. Items are sent asynchronously; as Acme's adders do, the writer waits
  whenever more than `max_in_flight_items` are unconfirmed by the server, so pending
  items cannot pile up, and `flush`/`close` wait for all of them.
  """

  def __init__(self, client, table: str, layout: replay.TransitionLayout,
               priority: float = 1.0, max_in_flight_items: int = 64):
    self._client = client
    self._table = table
    self._layout = layout
    self._priority = priority
    self._max_in_flight_items = max_in_flight_items
    self._writer = None
    self._observation = None

  def _write(self, packed: np.ndarray) -> None:
    if self._writer is None:
      self._writer = self._client.trajectory_writer(num_keep_alive_refs=1)
    for row in packed:
      self._writer.append({replay.COLUMN: row})
      self._writer.create_item(table=self._table, priority=self._priority,
                               trajectory={replay.COLUMN: self._writer.history[replay.COLUMN][-1]})
    self._writer.flush(self._max_in_flight_items)

  def add_first(self, timestep: dm_env.TimeStep) -> None:
    self._observation = timestep.observation

  def add(self, action, next_timestep: dm_env.TimeStep) -> None:
    transition = transition_from_timesteps(self._observation, action, next_timestep)
    self._write(self._layout.pack(transition)[None])
    self._observation = next_timestep.observation

  def add_batch(self, transitions: types.Transition) -> None:
    """Writes N transitions given as one `types.Transition` of [N, ...] arrays."""
    self._write(self._layout.pack(transitions))

  def flush(self) -> None:
    if self._writer is not None:
      self._writer.flush()

  def close(self) -> None:
    """Waits until every item is in the table, then closes the writer."""
    if self._writer is not None:
      self._writer.flush()
      self._writer.close()
      self._writer = None
