"""A dm_env wrapper that concatenates a dict of observations into one float32 vector."""

from typing import Dict, Tuple

import dm_env
from dm_env import specs
import numpy as np

from environments import wrapper


def observation_layout(observation_spec: Dict[str, specs.Array]) -> Tuple[Tuple[str, int], ...]:
  """The (name, size) of each part of the flat vector, in order."""
  return tuple((name, int(np.prod(spec.shape, dtype=int)))
               for name, spec in observation_spec.items())


class FlatObservationWrapper(wrapper.EnvironmentWrapper):
  """Flattens dm_control's ordered observation dict into a float32 vector.

  The vector is the concatenation of the dict's entries in their order (see
  `layout`); reward, discount and the physics pass through unchanged.
  """

  def __init__(self, environment):
    super().__init__(environment)
    self.layout = observation_layout(environment.observation_spec())
    size = sum(n for _, n in self.layout)
    self._spec = specs.Array(shape=(size,), dtype=np.float32, name='observation')

  def _flatten(self, timestep: dm_env.TimeStep) -> dm_env.TimeStep:
    parts = [np.asarray(v, dtype=np.float32).ravel() for v in timestep.observation.values()]
    return timestep._replace(observation=np.concatenate(parts))

  def reset(self) -> dm_env.TimeStep:
    return self._flatten(self._environment.reset())

  def step(self, action) -> dm_env.TimeStep:
    return self._flatten(self._environment.step(action))

  def observation_spec(self):
    return self._spec
