"""BCQ-Lagrangian's hyperparameters: BCQ (Fujimoto et al. 2019) with a cost critic and a multiplier.

Sources: BCQ = github sfujim/BCQ, continuous_BCQ/BCQ.py; OSRL = github liuzuxin/OSRL,
osrl/algorithms/bcql.py and examples/configs/bcql_configs.py; the CPQ authors = github
ryanxhr/CPQ (their BCQ-L: log-lambda Adam lr 1e-5, phi 0.05).
"""

import dataclasses
from typing import Optional

from cpq_acme import errors
from cpq_acme.utils import config_utils
from cpq_acme.learning import bcq
from cpq_acme.learning import lagrange as lagrange_lib

SELECTION_RULES = ('lagrangian', 'safe_argmax')


class BCQLagConfigError(errors.ConfigError):
  """A BCQLagConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class BCQLagConfig(bcq.BCQConfig):
  """Hyperparameters of BCQ-L. Each default says where it comes from.

  BCQ's hyperparameters (the widths, phi, lmbda, beta, the step sizes, batch size,
  discount, tau, the numbers of candidates) are the fields of `bcq.BCQConfig`, with its
  defaults; critic_hidden and lmbda serve the reward and the cost critics alike.

  Attributes:
    num_reward_critics: reward critics (2: BCQ's twin).
    num_cost_critics: cost critics (2: OSRL's EnsembleDoubleQCritic is a twin).
    cost_threshold: l, the limit on the discounted cost; the constraint is
      E_s[Q_c(s, pi(s))] <= l over the data's states (Q_c(s, a) estimates the discounted
      cost-to-go, so l is used as it is). None means the launcher sets it from
      `environments.domain_spec(domain).cost_threshold`; a learner refuses None.
    selection_rule: how the policy picks among its candidates, in the targets and at
      evaluation alike (so the critics evaluate the policy that acts):
      'lagrangian' (default): argmax of Q_r - lambda Q_c (lambda = 0 is BCQ itself);
      'safe_argmax': argmax of Q_r among the candidates with Q_c <= l, or the lowest Q_c
      if none is (the multiplier still trains xi).
    lagrange: the cost multiplier lambda (`cpq_acme.learning.lagrange`). kind 'pid' (default: the
      PID Lagrangian with OSRL's BCQ-L gains (0.1, 0.003, 0.001), started at 0 as OSRL's
      controller; it reacts within hundreds of updates and damps the integral's
      oscillation) or 'gradient' (the CPQ authors': Adam on log lambda with learning_rate
      1e-5, so lambda changes by a factor e in about 1e5 updates; it needs init > 0:
      `--config lagrange.kind=gradient,lagrange.init=1`). max_value 1e3, our choice: costs
      and rewards here are both within two orders of magnitude of each other.
    normalise_actor: divide the actor's objective Q_r - lambda Q_c by 1 + lambda (True, our
      choice, as the suite's SAC-Lagrangian: the gradient's scale stays that of one
      critic's, whatever lambda is; the argmax selections are unaffected).
    updates_per_call: updates run in one jitted `lax.scan` call (10, as every agent).
  """
  num_reward_critics: int = 2
  num_cost_critics: int = 2
  cost_threshold: Optional[float] = None
  selection_rule: str = 'lagrangian'
  lagrange: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='pid', init=0.0, learning_rate=1e-5, pid=(0.1, 0.003, 0.001), max_value=1e3)
  normalise_actor: bool = True
  updates_per_call: int = 10

  def __post_init__(self):
    self.check_bcq_fields(BCQLagConfigError)
    config_utils.check(
        self, BCQLagConfigError, choices={'selection_rule': SELECTION_RULES},
        at_least_one=('num_reward_critics', 'num_cost_critics', 'updates_per_call'),
        non_negative=('cost_threshold',))

  def limit(self) -> float:
    """l, the constraint's limit on E_s[Q_c(s, pi(s))]; a clear error if it is not set."""
    return config_utils.cost_limit(self, BCQLagConfigError)
