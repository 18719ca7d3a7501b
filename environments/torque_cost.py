"""A dm_env wrapper that adds a per-step torque cost to a dm_control environment.

The cost of a control step is the applied actuator torque summed over joints and
normalised by the largest torque the actuators can apply, so that it lies in [0, 1]:

    c_t = mean over physics substeps of  sum_j |gear_j * actuator_force_j| / sum_j gear_j

It is read from `physics.data.actuator_force` after every physics substep, not
recomputed from the action, so that control clipping and the actuator model count.

The environment's reward becomes a dict `{'reward': r_t, 'cost': c_t}` with a
matching nested `reward_spec()`: plain dm_env code reads the cost from the
TimeStep alone, and a policy, which sees only `observation`, never sees it.
"""

import contextlib
from typing import Any, Callable, Optional

import dm_env
import mujoco
from dm_env import specs
import numpy as np

from environments import wrapper

REWARD_KEY = 'reward'
COST_KEY = 'cost'

_NOT_MOTORS = ('torque cost needs every actuator to be a plain motor '
               '(gear > 0, no activation dynamics); actuators {} are not')


def torque_cost(physics) -> float:
  """Normalised applied torque of the physics' current state, in [0, 1]."""
  gear = np.abs(physics.model.actuator_gear[:, 0])
  return _normalised_torque(gear, np.sum(gear), physics.data.actuator_force)


def _normalised_torque(gear, gear_sum, force) -> float:
  return float(np.sum(np.abs(gear * force)) / gear_sum)


class _SubstepTorqueMeter:
  """Stands in for `physics.step` and sums the torque cost of every substep.

  dm_control's `control.Environment.step` advances the physics with one call
  `physics.step(n_sub_steps)`; this meter runs those substeps one at a time so that
  the cost of each is read from `physics.data` right after it.

  A substep is what `physics.step(1)` runs (dm_control's legacy step with an Euler
  integrator, these domains': `mj_step2` then `mj_step1`), called on MuJoCo directly, and
  dm_control's invalid-state check wraps the control step's substeps once rather than each
  (MuJoCo's warning counters add up, so a warning in any substep still raises or logs as
  before). The physics and the costs are the same, bit for bit, and a walker step (10
  substeps) takes 290-350 us against 543 (`tests/test_environments.py` checks them against
  `physics.step(1)`). Any other integrator or step mode takes `physics.step(1)`
  a substep.
  """

  def __init__(self, physics):
    self._physics = physics
    self._step = physics.step
    # torque_cost's constants, read once (the same operations a substep, so the same bits).
    self._gear = np.abs(physics.model.actuator_gear[:, 0])
    self._gear_sum = np.sum(self._gear)
    self._direct = (getattr(physics, 'legacy_step', False) and
                    physics.model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER.value)
    self.reset()

  def reset(self) -> None:
    self.total = 0.0
    self.count = 0

  def _mujoco_substep(self) -> None:
    model, data = self._physics.model.ptr, self._physics.data.ptr
    mujoco.mj_step2(model, data)
    mujoco.mj_step1(model, data)

  def __call__(self, nstep: int = 1) -> None:
    physics = self._physics
    if self._direct:
      substep, checked = self._mujoco_substep, physics.check_invalid_state()
    else:
      substep, checked = (lambda: self._step(1)), contextlib.nullcontext()
    with checked:
      for _ in range(nstep):
        substep()
        self.total += _normalised_torque(self._gear, self._gear_sum,
                                         physics.data.actuator_force)
        self.count += 1

  def mean(self) -> float:
    return self.total / max(self.count, 1)


class TorqueCostWrapper(wrapper.EnvironmentWrapper):
  """Adds the normalised torque cost to the reward of a dm_control environment."""

  def __init__(self, environment):
    super().__init__(environment)
    physics = environment.physics
    model = physics.model
    not_motors = [i for i in range(model.nu)
                  if model.actuator_gear[i, 0] <= 0 or model.actuator_dyntype[i] != 0]
    if not_motors:
      raise ValueError(_NOT_MOTORS.format(not_motors))
    self._meter = _SubstepTorqueMeter(physics)
    physics.step = self._meter

  def step(self, action) -> dm_env.TimeStep:
    self._meter.reset()
    timestep = self._environment.step(action)
    if timestep.first():  # The wrapped environment auto-reset: no reward yet.
      return timestep
    cost = np.float64(np.clip(self._meter.mean(), 0.0, 1.0))
    reward = {REWARD_KEY: np.float64(timestep.reward), COST_KEY: cost}
    return timestep._replace(reward=reward)

  def reward_spec(self):
    return {
        REWARD_KEY: self._environment.reward_spec(),
        COST_KEY: specs.BoundedArray(
            shape=(), dtype=np.float64, minimum=0.0, maximum=1.0, name=COST_KEY),
    }
