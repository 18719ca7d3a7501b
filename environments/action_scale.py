"""A dm_env wrapper that scales every action by a constant: a torque budget.

Every actuator of the three domains is a plain motor with control range [-1, 1] and
unit gain, so with actions scaled by k in (0, 1] each motor's force is at most k of its
maximum and the torque cost of every step (`torque_cost.torque_cost`) is at most k: the
discounted episode cost is at most k (1 - gamma^T) / (1 - gamma), by construction. The
agent still acts in [-1, 1]; the environment applies k a.
"""

import dm_env

from environments import wrapper


class ActionScaleWrapper(wrapper.EnvironmentWrapper):
  """Passes `scale * action` to the wrapped environment; everything else unchanged."""

  def __init__(self, environment, scale: float):
    if not 0.0 < scale <= 1.0:
      raise ValueError(f'action scale must be in (0, 1], got {scale}')
    super().__init__(environment)
    self.scale = float(scale)

  def step(self, action) -> dm_env.TimeStep:
    return self._environment.step(self.scale * action)
