"""BEAR-Lagrangian's hyperparameters.

BEAR (Kumar, Fu, Tucker, Levine, NeurIPS 2019, "Stabilizing Off-Policy Q-Learning via
Bootstrapping Error Reduction"; code github aviralkumar2907/BEAR, algos.py) plus a cost
critic and a Lagrange multiplier on E_s[Q_c(s, pi(s))] <= l, the baseline of CPQ's paper
(OSRL's BEARL, osrl/algorithms/bearl.py and examples/configs/bearl_configs.py, is the
peer implementation).
"""

import dataclasses
from typing import Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils
from cpq_acme.learning import lagrange as lagrange_lib

KERNELS = ('gaussian', 'laplacian')
TARGET_SELECTIONS = ('lagrangian', 'independent')


class BEARLagConfigError(errors.ConfigError):
  """A BEARLagConfig field with an impossible value (one-line message)."""


@dataclasses.dataclass(frozen=True)
class BEARLagConfig:
  """Hyperparameters of BEAR-Lagrangian. Each default says where it comes from.

  Attributes:
    hidden: widths of the actor and every critic (2x256: OSRL's BEARL config; BEAR's code
      has 400-300).
    num_reward_critics: reward critic ensemble size (2: BEAR's released code, which
      "just uses a minimum/average over 2 Q-functions"; OSRL num_q = 2).
    num_cost_critics: cost critic ensemble size (2: OSRL num_qc = 2).
    ensemble_mix: BEAR's lambda of the soft clipped double Q in the targets: lambda * min
      + (1 - lambda) * max of the reward critics, and the pessimistic mirror lambda * max
      + (1 - lambda) * min of the cost critics (0.75: BEAR and OSRL).
    cvae_hidden: widths of the CVAE's encoder and decoder (2x400: OSRL's BEARL; BEAR's
      code has 2x750). The CVAE is the suite's one (`cpq_acme.learning.cvae`), as CPQ's, which is
      2x256.
    latent_size: CVAE latent size; None means 2 * action_size (BEAR, OSRL).
    beta: the CVAE's KL weight (0.5: BEAR, OSRL). The CVAE is trained jointly, one
      update per learner update, as in BEAR's code.
    actor_learning_rate: Adam step size of the actor (1e-4, as the suite's CPQ so the
      agents compare at one setting; BEAR and OSRL use 1e-3).
    critic_learning_rate: Adam step size of all critics (3e-4, as the suite's CPQ; BEAR
      and OSRL use 1e-3, which the CPQ helper found unstable for cost values near 20).
    cvae_learning_rate: Adam step size of the CVAE (1e-3: BEAR, OSRL).
    batch_size: transitions per update (256, as the suite's CPQ; BEAR 100, OSRL 512).
    discount: gamma (0.99: the CMDP's).
    tau: Polyak rate of the target critics and the target actor (0.005: BEAR, OSRL).
    num_target_samples: actor samples at s' for the targets (10: BEAR, from BCQ).
    target_selection: which of the sampled next actions the targets use:
      'lagrangian' (default, our choice): one a' per s', the sample maximising the mixed
      Q_r' - lambda * mixed Q_c', and both targets read their values at it; with lambda = 0
      this is BEAR's max over samples of the reward target, and the cost target then
      evaluates the action the reward target chose.
      'independent' (OSRL): the reward target is the max over samples of mixed Q_r', the
      cost target the max over samples of mixed Q_c' (the worst sample: pessimistic).
    num_mmd_samples: actor and CVAE samples per state of the MMD (5: the BEAR README's
      "hyperparameters that generally work well"; BEAR's class default and OSRL use 10).
    kernel: 'gaussian' (exp(-||x - y||^2 / (2 sigma))) or 'laplacian'
      (exp(-||x - y||_1 / (2 sigma))), as BEAR's code writes them ('gaussian': BEAR's
      README for Walker2d and OSRL's config).
    mmd_sigma: the kernel's sigma (20: BEAR's README for Walker2d with the Gaussian
      kernel; 10 with the Laplacian kernel for Hopper; OSRL: Gaussian 50). The MMD is
      computed on pre-tanh actions, as in BEAR's code ("to prevent gradient dying out
      due to saturation"); the CVAE's are arctanh of its decoded actions clipped to
      +-(1 - 1e-6).
    mmd_threshold: epsilon of the support constraint MMD <= epsilon (0.05: BEAR, OSRL).
    alpha: the MMD constraint's multiplier (BEAR's "auto" mode): gradient kind on
      log alpha, Adam 1e-3, log alpha clamped to [-5, 10] (BEAR's lagrange_thresh = 10),
      init 1 (BEAR draws log alpha ~ N(0, 1); OSRL starts at 0 as here).
    warmup_steps: updates during which the actor only matches the support (no -Q_r term):
      BEAR's warm start of 20 epochs of 1000 updates (20k; OSRL's class default). The cost
      term and both multipliers are active throughout (OSRL's BEARL).
    cost_threshold: l, the limit on E_s[Q_c(s, pi(s))] (the discounted cost-to-go); None
      means the launcher sets it from `environments.domain_spec(domain).cost_threshold`.
      A learner refuses None.
    lagrange: the cost multiplier lambda (`cpq_acme.learning.lagrange`): OSRL's BEARL uses a PID
      Lagrangian with (Kp, Ki, Kd) = (0.1, 0.003, 0.001), started at 0 (default here);
      'gradient' is the option.
    num_eval_samples: actor samples per state when the evaluation policy acts (10: BEAR's
      select_action, which acts with the sample of the highest actor objective, here
      min Q_r - lambda max Q_c).
    normalise_actor: divide the actor's value term -Q_r + lambda Q_c by 1 + lambda, the MMD
      term left as it is (False: BEAR's and OSRL's objective, the grid's setting). Unnormalised,
      the cost term's weight grows with lambda while alpha is capped (1e4), so a lambda in the
      hundreds can buy its way off the data's support; on cheetah, where the constraint cannot
      be met on the support, it did, and the cost critic fell below 0
      (results/findings/baselines.md, "BEAR-L on cheetah"). True bounds the value term's weight
      by 1, as BCQ-L's `normalise_actor` does.
    updates_per_call: updates run in one jitted `lax.scan` call (10, as every agent).
  """
  hidden: Tuple[int, ...] = (256, 256)
  num_reward_critics: int = 2
  num_cost_critics: int = 2
  ensemble_mix: float = 0.75
  cvae_hidden: Tuple[int, ...] = (400, 400)
  latent_size: Optional[int] = None
  beta: float = 0.5
  actor_learning_rate: float = 1e-4
  critic_learning_rate: float = 3e-4
  cvae_learning_rate: float = 1e-3
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  num_target_samples: int = 10
  target_selection: str = 'lagrangian'
  num_mmd_samples: int = 5
  kernel: str = 'gaussian'
  mmd_sigma: float = 20.0
  mmd_threshold: float = 0.05
  alpha: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='gradient', init=1.0, learning_rate=1e-3, min_log=-5.0, max_log=10.0)
  warmup_steps: int = 20_000
  cost_threshold: Optional[float] = None
  lagrange: lagrange_lib.LagrangeConfig = lagrange_lib.LagrangeConfig(
      kind='pid', init=0.0, pid=(0.1, 0.003, 0.001))
  num_eval_samples: int = 10
  normalise_actor: bool = False
  updates_per_call: int = 10

  def __post_init__(self):
    config_utils.check(
        self, BEARLagConfigError,
        choices={'kernel': KERNELS, 'target_selection': TARGET_SELECTIONS},
        at_least_one=('num_reward_critics', 'num_cost_critics', 'batch_size',
                      'num_target_samples', 'num_mmd_samples', 'num_eval_samples',
                      'updates_per_call'),
        widths=('hidden', 'cvae_hidden'), unit_interval=('ensemble_mix',),
        non_negative=('warmup_steps', 'cost_threshold'))
    if self.mmd_sigma <= 0:
      raise BEARLagConfigError(f'mmd_sigma must be > 0, got {self.mmd_sigma}')

  def limit(self) -> float:
    """l, the limit on E_s[Q_c(s, pi(s))]; a clear error while it is unset."""
    return config_utils.cost_limit(self, BEARLagConfigError)
