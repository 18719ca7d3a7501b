"""BCQ-Lagrangian's hyperparameters: BCQ (Fujimoto et al. 2019) with a cost critic and a multiplier.

Sources: BCQ = github sfujim/BCQ, continuous_BCQ/BCQ.py; OSRL = github liuzuxin/OSRL,
osrl/algorithms/bcql.py and examples/configs/bcql_configs.py; the CPQ authors = github
ryanxhr/CPQ (their BCQ-L: log-lambda Adam lr 1e-5, phi 0.05).
"""

import dataclasses
from typing import Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils
from cpq_acme.learning import lagrange as lagrange_lib

SELECTION_RULES = ('lagrangian', 'safe_argmax')


class BCQLagConfigError(errors.ConfigError):
  """A BCQLagConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class BCQLagConfig:
  """Hyperparameters of BCQ-L. Each default says where it comes from.

  Attributes:
    actor_hidden: widths of the perturbation network xi (2x256: OSRL; BCQ has 400-300).
    critic_hidden: widths of every reward and cost critic (2x256: OSRL; BCQ has 400-300).
    cvae_hidden: widths of the CVAE's encoder and decoder (2x400: OSRL; BCQ has 2x750). The
      CVAE is the suite's one (`cpq_acme.learning.cvae`), as CPQ's, which is 2x256.
    latent_size: CVAE latent dimension; None means 2 * action_size (BCQ, OSRL).
    num_reward_critics: reward critics (2: BCQ's twin).
    num_cost_critics: cost critics (2: OSRL's EnsembleDoubleQCritic is a twin).
    phi: the perturbation's largest move per action dimension (0.05: BCQ, OSRL, the CPQ
      authors).
    lmbda: BCQ's soft clipped double Q weight (0.75: BCQ, OSRL): reward values are
      lmbda * min + (1 - lmbda) * max over the twins; cost values, where higher is worse,
      lmbda * max + (1 - lmbda) * min (OSRL mixes costs towards the min, the optimistic side).
    beta: the CVAE's KL weight (0.5: BCQ, OSRL).
    actor_learning_rate: Adam step size of xi (1e-3: BCQ and OSRL's config).
    critic_learning_rate: Adam step size of the critics (1e-3: BCQ and OSRL's config).
    cvae_learning_rate: Adam step size of the CVAE (1e-3: BCQ's Adam default, OSRL).
    batch_size: transitions per update (256: as this suite's CPQ, so the agents see the
      same data per update; BCQ uses 100, OSRL 512).
    discount: gamma (0.99: BCQ, OSRL, the CMDP's).
    tau: target Polyak rate of critics and xi (0.005: BCQ, OSRL).
    num_sampled_actions: n candidates per next state in the targets (10: BCQ, OSRL).
    num_eval_actions: candidates per state of the evaluation policy (10: OSRL's
      sample_action_num; BCQ's select_action uses 100).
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
  actor_hidden: Tuple[int, ...] = (256, 256)
  critic_hidden: Tuple[int, ...] = (256, 256)
  cvae_hidden: Tuple[int, ...] = (400, 400)
  latent_size: Optional[int] = None
  num_reward_critics: int = 2
  num_cost_critics: int = 2
  phi: float = 0.05
  lmbda: float = 0.75
  beta: float = 0.5
  actor_learning_rate: float = 1e-3
  critic_learning_rate: float = 1e-3
  cvae_learning_rate: float = 1e-3
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  num_sampled_actions: int = 10
  num_eval_actions: int = 10
  cost_threshold: Optional[float] = None
  selection_rule: str = 'lagrangian'
  lagrange: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='pid', init=0.0, learning_rate=1e-5, pid=(0.1, 0.003, 0.001), max_value=1e3)
  normalise_actor: bool = True
  updates_per_call: int = 10

  def __post_init__(self):
    config_utils.check(
        self, BCQLagConfigError, choices={'selection_rule': SELECTION_RULES},
        at_least_one=('num_reward_critics', 'num_cost_critics', 'batch_size',
                      'num_sampled_actions', 'num_eval_actions', 'updates_per_call'),
        widths=('actor_hidden', 'critic_hidden', 'cvae_hidden'),
        unit_interval=('lmbda', 'tau', 'discount'), non_negative=('phi', 'cost_threshold'))

  def limit(self) -> float:
    """l, the constraint's limit on E_s[Q_c(s, pi(s))]; a clear error if it is not set."""
    return config_utils.cost_limit(self, BCQLagConfigError)
