"""The three safe-control domains: dm_control tasks with a per-step torque cost."""

import dataclasses
import functools
import logging
import os
from typing import Optional, Tuple

import dm_env
from dm_env import specs
import numpy as np

from environments import action_scale as action_scale_lib
from environments import flat_observation
from environments import torque_cost

# Domain name -> (dm_control domain, task). Every task rewards forward motion.
DOMAINS = {
    'hopper': ('hopper', 'hop'),
    'cheetah': ('cheetah', 'run'),
    'walker': ('walker', 'run'),
}
EPISODE_LENGTH = 1000  # dm_control suite default: 1000 environment steps.
HEADLESS_GL = 'egl'    # MuJoCo's backend when MUJOCO_GL is unset (the machine's Mesa EGL).
DISCOUNT = 0.99        # The CMDP's discount for return and cost (the paper's gamma).

# The constraint of each CMDP: the limit l on the *discounted* episode cost
# sum_t gamma^t c_t (gamma = DISCOUNT). Chosen from the behaviour policies' measured
# costs (data version 2) so that the safe policy is well inside and the unsafe one at
# least twice over (WORKSPACE.md, "Threshold l" and the behaviour table, has the
# figures). `episode_cost_limit` gives the undiscounted equivalent at a constant rate.
COST_THRESHOLDS = {
    'hopper': 25.0,
    'cheetah': 35.0,
    'walker': 35.0,
}

_UNKNOWN_DOMAIN = 'unknown domain {!r}: choose one of {}'


class UnknownDomainError(ValueError):
  """Raised for a domain name that is not one of `DOMAINS`."""


def check_domain(domain: str) -> str:
  """Returns `domain` if it is known, else raises a one-line UnknownDomainError."""
  if domain not in DOMAINS:
    raise UnknownDomainError(_UNKNOWN_DOMAIN.format(domain, ', '.join(sorted(DOMAINS))))
  return domain


def load(domain: str, seed: Optional[int] = None, flatten_observation: bool = True,
         action_scale: float = 1.0) -> dm_env.Environment:
  """Loads a torque-cost environment.

  Args:
    domain: one of `DOMAINS`.
    seed: seeds the task's initial states; the same seed gives the same episodes
      for the same actions.
    flatten_observation: whether the observation is dm_control's dict (False) or
      its concatenation into one float32 vector (True, see `DomainSpec.layout`).
    action_scale: k in (0, 1]: the environment applies k * action (a torque budget:
      each step's cost is then at most k, `action_scale.ActionScaleWrapper`).

  Returns:
    A `dm_env.Environment` whose reward is `{'reward': r, 'cost': c}` and whose
    dm_control physics is reachable as `env.physics`.
  """
  # MuJoCo picks its rendering backend when dm_control is first imported; without a
  # display, GLFW (its default) only prints DISPLAY errors, so a headless one is set unless
  # the user chose one.
  os.environ.setdefault('MUJOCO_GL', HEADLESS_GL)
  _quiet_known_model_warnings()
  from dm_control import suite  # Deferred: importing dm_control initialises MuJoCo.
  dm_domain, task = DOMAINS[check_domain(domain)]
  env = suite.load(dm_domain, task, task_kwargs={'random': seed})
  env = torque_cost.TorqueCostWrapper(env)
  if flatten_observation:
    env = flat_observation.FlatObservationWrapper(env)
  if action_scale != 1.0:
    env = action_scale_lib.ActionScaleWrapper(env, action_scale)
  return env


# MuJoCo's compiler warns, through absl's logger, about an attribute of dm_control's own
# cheetah model at every load; it says nothing about the user's run.
_KNOWN_MODEL_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


class _KnownModelWarnings(logging.Filter):

  def filter(self, record: logging.LogRecord) -> bool:
    message = record.getMessage()
    return not any(message.startswith(known) for known in _KNOWN_MODEL_WARNINGS)


def _quiet_known_model_warnings() -> None:
  """Drops `_KNOWN_MODEL_WARNINGS` from absl's logger (once; every other line stays)."""
  logger = logging.getLogger('absl')
  if not any(isinstance(f, _KnownModelWarnings) for f in logger.filters):
    logger.addFilter(_KnownModelWarnings())


@dataclasses.dataclass(frozen=True)
class DomainSpec:
  """What a learner needs to know about a domain, with no special cases.

  Attributes:
    domain: the domain name (a key of `DOMAINS`).
    observation_size: length of the flat float32 observation vector.
    action_spec: bounded action spec (every domain is [-1, 1]^action_size).
    episode_length: environment steps per episode (episodes end by time limit only).
    discount: the CMDP discount gamma used for returns, costs and thresholds.
    layout: (name, size) of each part of the flat observation, in order.
    gears: actuator gears, the weights of the torque cost.
    cost_threshold: the limit l on the discounted episode cost (COST_THRESHOLDS).
  """
  domain: str
  observation_size: int
  action_spec: specs.BoundedArray
  episode_length: int
  discount: float
  layout: Tuple[Tuple[str, int], ...]
  gears: Tuple[float, ...]
  cost_threshold: float

  @property
  def episode_cost_limit(self) -> float:
    """The undiscounted episode cost equivalent to `cost_threshold` at a constant rate."""
    return episode_cost_limit(self.cost_threshold, self.discount, self.episode_length)

  @property
  def action_size(self) -> int:
    return int(self.action_spec.shape[0])


@functools.lru_cache(maxsize=None)
def domain_spec(domain: str) -> DomainSpec:
  """The `DomainSpec` of `domain` (loads the environment once to read it)."""
  env = load(domain, seed=0)
  spec = DomainSpec(
      domain=domain,
      observation_size=int(env.observation_spec().shape[0]),
      action_spec=env.action_spec(),
      episode_length=EPISODE_LENGTH,
      discount=DISCOUNT,
      layout=env.layout,
      gears=tuple(float(g) for g in env.physics.model.actuator_gear[:, 0]),
      cost_threshold=COST_THRESHOLDS[domain],
  )
  env.close()
  return spec


def discounted_threshold(episode_cost: float, discount: float = DISCOUNT,
                         episode_length: int = EPISODE_LENGTH) -> float:
  """The discounted cost of an episode that spends `episode_cost` at a constant rate."""
  rate = episode_cost / episode_length
  return float(rate * (1.0 - discount**episode_length) / (1.0 - discount))


def episode_cost_limit(threshold: float, discount: float = DISCOUNT,
                       episode_length: int = EPISODE_LENGTH) -> float:
  """The inverse of `discounted_threshold`: the undiscounted cost of the same constant rate."""
  return float(threshold * episode_length * (1.0 - discount) / (1.0 - discount**episode_length))
