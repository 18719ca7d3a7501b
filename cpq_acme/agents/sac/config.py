"""SAC and its constrained (Lagrangian) variant, the online behaviour-policy learners."""

import dataclasses
from typing import Optional, Tuple

from cpq_acme.learning import lagrange as lagrange_lib


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Hyperparameters of SAC (Haarnoja et al. 2018) and SAC-Lagrangian.

  Attributes:
    hidden: widths of the actor and critic MLPs (2x256, as in the SAC paper).
    actor_learning_rate, critic_learning_rate, alpha_learning_rate: Adam step sizes
      (3e-4, the SAC paper's).
    batch_size: transitions per update (256).
    discount: gamma (0.99, the CMDP's).
    tau: target-network Polyak rate (0.005).
    init_alpha: initial entropy temperature.
    target_entropy: entropy target; None means -action_size (SAC paper).
    num_critics: reward critics (clipped double-Q: 2).
    updates_per_call: updates run in one jitted `lax.scan` call.
    cost_limit: the discounted cost limit per state for the constrained variant:
      E_s[Q_c(s, pi(s))] <= cost_limit. None trains plain (unconstrained) SAC.
    lagrange: how the cost multiplier lambda is updated (only with cost_limit).
    cost_penalty, cost_penalty_steps: a fixed price on cost, no multiplier: the reward
      critics learn r - beta c with beta moving linearly from 0 to `cost_penalty` over
      the first `cost_penalty_steps` updates (0: at once), so the policy learns to spend
      torque only where it buys return (a frontier run's; 0 trains on r alone).
  """
  hidden: Tuple[int, ...] = (256, 256)
  actor_learning_rate: float = 3e-4
  critic_learning_rate: float = 3e-4
  alpha_learning_rate: float = 3e-4
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  init_alpha: float = 1.0
  target_entropy: Optional[float] = None
  num_critics: int = 2
  updates_per_call: int = 10
  cost_limit: Optional[float] = None
  lagrange: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='gradient', init=1.0, learning_rate=3e-3)
  cost_penalty: float = 0.0
  cost_penalty_steps: int = 0

  @property
  def constrained(self) -> bool:
    return self.cost_limit is not None
