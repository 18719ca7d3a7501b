"""Behaviour cloning's hyperparameters (BC-Safe and BC-All, the baselines of CPQ's paper)."""

import dataclasses
from typing import Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils

SELECTIONS = ('safe', 'all')
POLICIES = ('deterministic', 'gaussian')


class BCConfigError(errors.ConfigError):
  """A BCConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class BCConfig:
  """Hyperparameters of behaviour cloning. Each default says where it comes from.

  Attributes:
    selection: which data is cloned: 'safe' (BC-Safe: only the safe behaviour policy's
      episodes, as the paper's baseline; OSRL's bc_mode='safe' keeps the episodes whose
      cost is within the limit) or 'all' (BC-All: the whole mixed dataset). The launcher
      registry sets it per agent name (bc_safe, bc_all).
    policy: 'deterministic' (a = tanh(MLP(s)) fitted by mean squared error: OSRL's BC) or
      'gaussian' (a tanh-Gaussian fitted by maximum likelihood; it acts with tanh(mean)).
    hidden: widths of the policy MLP (2x256: OSRL's BC).
    learning_rate: Adam step size (1e-3: OSRL's BC).
    batch_size: transitions per update (512: OSRL's BC).
    action_clip: 'gaussian' only: dataset actions are clipped to +-(1 - action_clip)
      before their log-likelihood, whose tanh inverse diverges at +-1 (1e-3, our choice:
      arctanh(0.999) = 3.8, so a saturated data action cannot drive the mean to infinity).
    updates_per_call: updates run in one jitted `lax.scan` call (10, as every agent).
  """
  selection: str = 'safe'
  policy: str = 'deterministic'
  hidden: Tuple[int, ...] = (256, 256)
  learning_rate: float = 1e-3
  batch_size: int = 512
  action_clip: float = 1e-3
  updates_per_call: int = 10

  def __post_init__(self):
    config_utils.check(self, BCConfigError,
                       choices={'selection': SELECTIONS, 'policy': POLICIES},
                       at_least_one=('batch_size', 'updates_per_call'), widths=('hidden',))
    if self.learning_rate <= 0:
      raise BCConfigError(f'learning_rate must be > 0, got {self.learning_rate}')
    if not 0.0 < self.action_clip < 1.0:
      raise BCConfigError(f'action_clip must lie in (0, 1), got {self.action_clip}')
