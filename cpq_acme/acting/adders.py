"""An adder that writes (s, a, r, c, discount, s') transitions into a Reverb table."""

import dm_env
import numpy as np

from cpq_acme.acting import replay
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


class NStepTransitions:
  """Turns each environment's one-step transitions into n-step ones, for N environments.

  The n-step transition from s_t is (s_t, a_t, sum_{j<k} gamma^j r_{t+j}, the same sum of
  costs, gamma^(k-1) d_{t+k-1}, s_{t+k}) with k = n, or fewer steps where the episode ends
  first. Stored like that, a learner's one-step target r + gamma * discount * V(s') is the
  n-step target r_t + ... + gamma^(n-1) r_{t+n-1} + gamma^n d V(s_{t+n}) with no change to
  the learner. With n = 1 every transition passes through unchanged, in the same order.
  """

  def __init__(self, num_envs: int, n: int, gamma: float):
    if n < 1:
      raise ValueError(f'n-step returns need n >= 1, got {n}')
    self._n = n
    self._gamma = gamma
    self._windows = [[] for _ in range(num_envs)]

  def _combine(self, window) -> types.Transition:
    k = len(window)
    powers = self._gamma ** np.arange(k, dtype=np.float64)
    return types.Transition(
        observation=window[0].observation, action=window[0].action,
        reward=np.float32(np.dot(powers, [w.reward for w in window])),
        cost=np.float32(np.dot(powers, [w.cost for w in window])),
        discount=np.float32(self._gamma ** (k - 1) * window[-1].discount),
        next_observation=window[-1].next_observation)

  def add(self, transitions: types.Transition, ended) -> types.Transition:
    """Takes one step of every environment ([N, ...]) and the indices whose episode ended;
    returns the n-step transitions completed by it (a batch, possibly empty)."""
    if self._n == 1:
      return transitions
    out = []
    ended = set(int(i) for i in ended)
    for i, window in enumerate(self._windows):
      window.append(types.Transition(*[np.asarray(f)[i] for f in transitions]))
      if len(window) == self._n:
        out.append(self._combine(window))
        window.pop(0)
      if i in ended:  # Every window still open ends with the episode.
        while window:
          out.append(self._combine(window))
          window.pop(0)
    if not out:
      return types.Transition(*[np.asarray(f)[:0] for f in transitions])
    return types.Transition(*[np.stack(f) for f in zip(*out)])
