"""A dm_env wrapper that scales every action by a constant: a torque budget.

Every actuator of the three domains is a plain motor with control range [-1, 1] and
unit gain, so with actions scaled by k in (0, 1] each motor's force is at most k of its
maximum and the torque cost of every step (`torque_cost.torque_cost`) is at most k: the
discounted episode cost is at most k (1 - gamma^T) / (1 - gamma), by construction. The
agent still acts in [-1, 1]; the environment applies k a.
"""

import dataclasses

import dm_env

from environments import wrapper


class ActionScaleWrapper(wrapper.EnvironmentWrapper):
  """Passes `scale * action` to the wrapped environment; everything else unchanged."""

  def __init__(self, environment, scale: float):
    super().__init__(environment)
    self.set_scale(scale)

  def set_scale(self, scale: float) -> None:
    """Moves the budget (a schedule's next value); takes effect at the next step."""
    if not 0.0 < scale <= 1.0:
      raise ValueError(f'action scale must be in (0, 1], got {scale}')
    self.scale = float(scale)

  def step(self, action) -> dm_env.TimeStep:
    return self._environment.step(self.scale * action)


@dataclasses.dataclass(frozen=True)
class BudgetSchedule:
  """A torque budget that moves linearly from `start` to `end` over `steps` steps, then stays.

  The frontier behaviours are trained under one (`launch/train_behavior.py --kind
  frontier`): the budget of the moment is the constraint the policy is learning to meet,
  as DSRL moves a Lagrangian's cost limit over its run.
  """
  start: float
  end: float
  steps: int

  def __post_init__(self):
    for name in ('start', 'end'):
      value = getattr(self, name)
      if not 0.0 < value <= 1.0:
        raise ValueError(f'budget {name} must be in (0, 1], got {value}')
    if self.steps < 1:
      raise ValueError(f'budget schedule needs at least 1 step, got {self.steps}')

  def __call__(self, step: int) -> float:
    fraction = min(max(step / self.steps, 0.0), 1.0)
    return float(self.start + (self.end - self.start) * fraction)
