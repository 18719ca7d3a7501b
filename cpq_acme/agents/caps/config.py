"""CAPS' hyperparameters (Chemingui et al., "Constraint-Adaptive Policy Switching for
Offline Safe Reinforcement Learning", AAAI 2025; the IQL instantiation, CAPS (IQL))."""

import dataclasses
from typing import Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils

BUDGET_RULES = ('discounted', 'undiscounted')
# What scores the heads at test time (`CAPSConfig.switch_critic`).
SWITCH_CRITICS = ('in_sample', 'head_fqe')


class CAPSConfigError(errors.ConfigError):
  """A CAPSConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class CAPSConfig:
  """Hyperparameters of CAPS (IQL). Each default says where it comes from.

  "CAPS' code" is github yassineCh/CAPS (`osrl/algorthims/capsiql.py`, its configs
  `examples/configs/capsiql_configs.py`); "Table 14" is the hyperparameter table of the
  paper's supplementary material.

  Attributes:
    hidden: widths of the actor's torso, every critic and every value network (2x256, the
      suite's width for every agent; CAPS' code and Table 14 use 2x512).
    num_heads: K, the actor's heads (2: CAPS' code's default; the supplementary's head
      ablation (Table 3) finds 2 heads "the simplest and safest", 4 and 8 a little more
      reward at some risk). Head 0 seeks reward, head K - 1 avoids cost, the heads
      between mix the two (see `losses.head_coefficients`).
    shared_torso: the heads share one torso MLP (True: CAPS' code, whose `MHGaussianPolicy`
      has one torso and a linear mean per head; the supplementary's ablation (Table 5)
      finds sharing better) or each head is its own MLP (False).
    reward_expectile: tau of the reward value V_r, the upper expectile of Q_r over the
      data's actions (0.7: Table 14 and CAPS' configs `iql_tau`, IQL's locomotion value).
    cost_expectile: tau of the cost value V_c, the same expectile on the *lower* side of
      Q_c: V_c estimates the cost-to-go of the cheapest in-support actions (0.7: Table 14,
      `iql_tau_cost`). CAPS' code fits the upper 0.7 expectile of Q on the negated cost
      (-c), which is this lower expectile of the cost (`losses.cost_value_loss`).
    beta: the inverse temperature of the reward advantage's weight exp(beta A_r) (3.0:
      Table 14 and CAPS' configs; IQL's locomotion value).
    cost_beta: the inverse temperature of the cost advantage's weight exp(cost_beta (-A_c))
      (3.0: CAPS' configs `beta_cost`; its training script's example line uses 5).
    max_weight: each exponentiated advantage is clipped at this value before the heads
      mix them (100: CAPS' code's `EXP_ADV_MAX` and `EXP_ADVC_MAX`, IQL's).
    actor_learning_rate: Adam step size of the actor (3e-4: Table 14).
    actor_decay_steps: the actor's step size falls along a cosine to 0 over this many
      updates, and stays 0 after (1e6: CAPS' code anneals over `max_steps` = 1e6 while
      training 1e5 updates, so over a 1e5-update run the rate falls by 2.4% only; 0: a
      constant rate).
    critic_learning_rate: Adam step size of the reward and cost Q critics (3e-4: Table 14).
    value_learning_rate: Adam step size of V_r and V_c (3e-4: Table 14).
    num_reward_critics: reward Q critics; their minimum is used (2: CAPS' `TwinQ`).
    num_cost_critics: cost Q critics; their maximum is used (2: CAPS' `TwinQ` on the
      negated cost, whose minimum is the cost's maximum).
    batch_size: transitions per update (256: the suite's; CAPS' code and Table 14: 512).
    discount: gamma (0.99: CAPS and the CMDP's).
    tau: Polyak rate of the Q critics' targets, from which the values learn (0.005: CAPS).
    cost_threshold: l, the limit on the discounted cost that the evaluation policy keeps
      by default; the learner does not use it (CAPS trains once for every threshold, and
      `CAPSBuilder.make_evaluation_policy(cost_threshold)` takes another). None: the
      launcher sets it from the domain or dataset.
    budget_rule: how the switch reads the budget left at step t of an episode with
      discounted cost so far D_t = sum_{k<t} gamma^k c_k and undiscounted cost C_t:
      'discounted' (default): a head fits where Q_c(s_t, a) <= (l - D_t) / gamma^t, i.e.
      D_t + gamma^t Q_c <= l, the suite's constraint sum_t gamma^t c_t <= l read at step
      t; 'undiscounted': CAPS' code's rule for an undiscounted episode limit L, a head fits
      where Q_c <= max(L - C_t, 0) (1 - gamma^(T - t)) / ((1 - gamma) (T - t)), the
      budget left spent at a constant rate over the T - t steps left, with L = l T (1 -
      gamma) / (1 - gamma^T), the undiscounted equivalent of l (both rules give l at t = 0).
    episode_length: T of the 'undiscounted' rule (1000: dm_control).
    switch_critic: what scores head k's action a_k for the switch.
      'head_fqe' (the default, this suite's departure): every head also gets a fitted Q
      evaluation of itself acting alone (`cpq_acme.learning.fqe`, one reward and one cost
      member per head), learned beside the rest from the same batches, and the switch
      reads Q_r and Q_c of head k from head k's own evaluation: the value of a_k *and
      then following head k*. On the v2 data it kept every threshold on walker and
      cheetah, where the in-sample switch spent 10-18% past each.
      'in_sample' (CAPS' code): the in-sample critics, Q(s, a_k) = x(s, a_k) + gamma
      V(s'), where V_c is the cost-to-go of the data's *cheapest* actions (the lower
      expectile), not of head k's; so the reward head's Q_c promises the cost head's
      future, and the switch overspends (`results/findings/caps.md`).
    fqe_learning_rate: Adam step size of the heads' evaluations (3e-4: CBPL's FQE).
    fqe_tau: Polyak rate of the heads' evaluations' targets (0.2: CBPL's FQE, at which a
      fixed policy's value settles within ~2k updates, `tests/test_fqe.py`).
    updates_per_call: updates run in one jitted `lax.scan` call (10, as every agent).

  Rewards and costs are used as the data hold them: CAPS' code scales DSRL's rewards by 0.1
  (OSRL's `reward_scale`, for per-step rewards of up to ~10 there) and its costs by 1;
  dm_control's per-step reward and the torque cost both lie in [0, 1] already.
  """
  hidden: Tuple[int, ...] = (256, 256)
  num_heads: int = 2
  shared_torso: bool = True
  reward_expectile: float = 0.7
  cost_expectile: float = 0.7
  beta: float = 3.0
  cost_beta: float = 3.0
  max_weight: float = 100.0
  actor_learning_rate: float = 3e-4
  actor_decay_steps: int = 1_000_000
  critic_learning_rate: float = 3e-4
  value_learning_rate: float = 3e-4
  num_reward_critics: int = 2
  num_cost_critics: int = 2
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  cost_threshold: Optional[float] = None
  budget_rule: str = 'discounted'
  episode_length: int = 1000
  switch_critic: str = 'head_fqe'
  fqe_learning_rate: float = 3e-4
  fqe_tau: float = 0.2
  updates_per_call: int = 10

  def __post_init__(self):
    config_utils.check(
        self, CAPSConfigError, choices={'budget_rule': BUDGET_RULES,
                                        'switch_critic': SWITCH_CRITICS},
        at_least_one=('num_heads', 'num_reward_critics', 'num_cost_critics', 'batch_size',
                      'episode_length', 'updates_per_call'),
        non_negative=('beta', 'cost_beta', 'actor_decay_steps', 'cost_threshold'),
        unit_interval=('reward_expectile', 'cost_expectile', 'tau', 'fqe_tau'),
        widths=('hidden',))
    if self.num_heads < 2:
      raise CAPSConfigError(f'num_heads must be >= 2 (a reward head and a cost head), '
                            f'got {self.num_heads}')
    for name in ('actor_learning_rate', 'critic_learning_rate', 'value_learning_rate',
                 'fqe_learning_rate', 'max_weight'):
      if not getattr(self, name) > 0:
        raise CAPSConfigError(f'{name} must be > 0, got {getattr(self, name)}')
    if not 0.0 < self.discount < 1.0:
      raise CAPSConfigError(f'discount must lie in (0, 1), got {self.discount}')

  def limit(self, cost_threshold: Optional[float] = None) -> float:
    """l: `cost_threshold` if given, else the config's (a one-line error while unset)."""
    if cost_threshold is not None:
      if cost_threshold < 0:
        raise CAPSConfigError(f'cost_threshold must be >= 0, got {cost_threshold}')
      return float(cost_threshold)
    return config_utils.cost_limit(self, CAPSConfigError)
