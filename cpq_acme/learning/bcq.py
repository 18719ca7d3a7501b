"""BCQ's machinery (Fujimoto, Meger, Precup, ICML 2019, "Off-Policy Deep RL without Exploration").

Batch-Constrained Q-learning acts only with actions close to the data: a generative model
of the behaviour policy (the CVAE of `cpq_acme.learning.cvae`) proposes n actions per state, a
perturbation network xi_phi(s, a) moves each by at most phi per dimension, and the policy
takes the candidate that scores best under the critics. Everything here is a pure
function, shared by BCQ-Lagrangian (`agents/bcq_lag`) and CBPL's best-response learner:

* `perturbation_network`: xi(s, a) = clip(a + phi * tanh(MLP(s, a)), -1, 1), phi = 0.05
  (BCQ's default, also OSRL's BCQ-L and the CPQ authors'), so |xi(s, a) - a| <= phi.
* `sample_candidates`: n CVAE decodes per state (prior samples clipped to [-0.5, 0.5]),
  perturbed: [n, B, A].
* `soft_clipped_min` / `soft_clipped_max`: BCQ's soft clipped double Q,
  lmbda * min + (1 - lmbda) * max over a critic ensemble (lmbda = 0.75), and its mirror
  lmbda * max + (1 - lmbda) * min for costs, where higher is worse.
* `argmax_index`, `safe_argmax_index`, `take`, `take_actions`: which candidate to act
  with, and the values and action at it. BCQ's target max_j Q(s', a_j) is
  `take(q, argmax_index(q))`; a constrained learner picks the candidate by its own rule
  and reads rewards and costs at that same candidate.
* `make_policy`: the jittable action selection policy(params, key, obs [B, O]) -> [B, A]
  for any rule `choose(choice_params, obs, candidates [n, B, A]) -> indices [B]`.
* `BCQConfig`: BCQ's hyperparameters, the fields that BCQ-L's and CBPL's configs inherit.

Shapes: B states, n candidates per state, A action dimensions, an ensemble axis first
for critic outputs ([K, n, B]).
"""

import dataclasses
from typing import Any, Callable, NamedTuple, Optional, Sequence, Tuple, Type

import haiku as hk
import jax.numpy as jnp

from cpq_acme import errors
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import networks as core_networks
from cpq_acme.utils import config_utils

PHI = 0.05     # BCQ's perturbation scale (fraction of the action range [-1, 1] per side).
LAMBDA = 0.75  # BCQ's soft clipped double-Q weight.


class BCQError(errors.ConfigError):
  """A BCQ component built or called with inconsistent arguments (one-line message)."""


def broadcast_states(obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
  """obs [B, O] broadcast to the leading axes of action [..., B, A]: [..., B, O]."""
  return jnp.broadcast_to(obs, action.shape[:-1] + obs.shape[-1:])


def perturbation_network(action_size: int, hidden: Sequence[int] = (400, 300),
                         phi: float = PHI) -> hk.Transformed:
  """xi(s, a): (obs [B, O], action [..., B, A]) -> the perturbed action [..., B, A].

  clip(a + phi * tanh(MLP(concat(s, a))), -1, 1), as BCQ's Actor (max_action = 1). Since
  a lies in [-1, 1], the clip only moves the output towards a: |xi(s, a) - a| <= phi.
  The last layer starts near zero (as the policy head of `core_networks`), so the
  untrained network leaves the CVAE's actions almost unchanged.

  Args:
    action_size: A.
    hidden: the MLP's widths (BCQ: 400, 300).
    phi: the largest move per action dimension (BCQ: 0.05).
  """
  if action_size < 1 or not hidden or phi < 0:
    raise BCQError(f'a perturbation network needs action_size >= 1, hidden layers and '
                   f'phi >= 0, got action_size={action_size}, hidden={tuple(hidden)}, phi={phi}')

  def forward(obs, action):
    if action.shape[-1] != action_size:
      raise BCQError(f'perturbation network built for actions of size {action_size}, '
                     f'got {action.shape[-1]}')
    x = jnp.concatenate([broadcast_states(obs, action), action], axis=-1)
    h = core_networks.mlp(hidden, name='perturbation_torso', activate_final=True)(x)
    out = hk.Linear(action_size, w_init=hk.initializers.VarianceScaling(1e-2),
                    name='perturbation_head')(h)
    return jnp.clip(action + phi * jnp.tanh(out), -1.0, 1.0)

  return hk.without_apply_rng(hk.transform(forward))


def sample_candidates(cvae: cvae_lib.CVAE, cvae_params, perturbation: hk.Transformed,
                      perturbation_params, obs: jnp.ndarray, key, num: int) -> jnp.ndarray:
  """`num` perturbed CVAE actions per state: xi(s, decode(s, z)), z ~ clip(N(0, I)): [num, B, A]."""
  decoded = cvae_lib.sample_actions(cvae_params, cvae, obs, key, num)
  return perturbation.apply(perturbation_params, obs, decoded)


def soft_clipped_min(q: jnp.ndarray, lmbda: float = LAMBDA) -> jnp.ndarray:
  """BCQ's soft clipped double Q for rewards: lmbda * min + (1 - lmbda) * max over axis 0."""
  return lmbda * jnp.min(q, axis=0) + (1.0 - lmbda) * jnp.max(q, axis=0)


def soft_clipped_max(q: jnp.ndarray, lmbda: float = LAMBDA) -> jnp.ndarray:
  """The pessimistic mirror for costs (higher is worse): lmbda * max + (1 - lmbda) * min."""
  return lmbda * jnp.max(q, axis=0) + (1.0 - lmbda) * jnp.min(q, axis=0)


def argmax_index(scores: jnp.ndarray) -> jnp.ndarray:
  """The best candidate of each state: scores [n, B] -> int indices [B]."""
  return jnp.argmax(scores, axis=0)


def safe_argmax_index(q_reward: jnp.ndarray, q_cost: jnp.ndarray, limit) -> jnp.ndarray:
  """The candidate with the highest reward value among those with Q_c <= limit.

  Where no candidate of a state is within the limit, the one with the lowest cost value.

  Args:
    q_reward, q_cost: [n, B] values of the candidates.
    limit: the cost limit on Q_c(s, a).

  Returns:
    int indices [B].
  """
  safe = q_cost <= limit
  best_safe = jnp.argmax(jnp.where(safe, q_reward, -jnp.inf), axis=0)
  return jnp.where(jnp.any(safe, axis=0), best_safe, jnp.argmin(q_cost, axis=0))


def take(values: jnp.ndarray, index: jnp.ndarray) -> jnp.ndarray:
  """The values of the chosen candidates: values [..., n, B], index [B] -> [..., B]."""
  idx = jnp.broadcast_to(index, values.shape[:-2] + (1,) + index.shape)
  return jnp.take_along_axis(values, idx, axis=-2)[..., 0, :]


def take_actions(candidates: jnp.ndarray, index: jnp.ndarray) -> jnp.ndarray:
  """The chosen actions: candidates [n, B, A], index [B] -> [B, A]."""
  return jnp.take_along_axis(candidates, index[None, :, None], axis=0)[0]


class PolicyParams(NamedTuple):
  """What the selection policy of `make_policy` reads.

  Attributes:
    cvae: the CVAE's parameters.
    perturbation: xi's parameters.
    choice: whatever the policy's `choose` function reads (critic parameters, multipliers).
  """
  cvae: Any
  perturbation: Any
  choice: Any


def make_policy(cvae: cvae_lib.CVAE, perturbation: hk.Transformed,
                choose: Callable[[Any, jnp.ndarray, jnp.ndarray], jnp.ndarray],
                num_candidates: int = 10) -> Callable:
  """BCQ's action selection as a jittable policy(params: PolicyParams, key, obs [B, O]) -> [B, A].

  Decodes `num_candidates` CVAE samples per state, perturbs them with xi and acts with
  the candidate `choose(params.choice, obs, candidates [n, B, A]) -> int [B]` picks, e.g.
  `argmax_index(Q_1(s, candidates))` for BCQ (which uses 100 candidates at evaluation).
  """
  if num_candidates < 1:
    raise BCQError(f'num_candidates must be >= 1, got {num_candidates}')

  def policy(params: PolicyParams, key, obs):
    candidates = sample_candidates(cvae, params.cvae, perturbation, params.perturbation,
                                   obs, key, num_candidates)
    return take_actions(candidates, choose(params.choice, obs, candidates))

  return policy


@dataclasses.dataclass(frozen=True)
class BCQConfig:
  """BCQ's hyperparameters: the fields of every agent config built on BCQ (BCQ-L, CBPL).

  Each default says where it comes from. Sources: BCQ = github sfujim/BCQ,
  continuous_BCQ/BCQ.py; OSRL = github liuzuxin/OSRL, osrl/algorithms/bcql.py and
  examples/configs/bcql_configs.py; the CPQ authors = github ryanxhr/CPQ.

  Attributes:
    actor_hidden: widths of the perturbation network xi (2x256: OSRL; BCQ has 400-300).
    critic_hidden: widths of every critic (2x256: OSRL; BCQ has 400-300).
    cvae_hidden: widths of the CVAE's encoder and decoder (2x400: OSRL; BCQ has 2x750). The
      CVAE is the suite's one (`cpq_acme.learning.cvae`), as CPQ's, which is 2x256.
    latent_size: CVAE latent dimension; None means 2 * action_size (BCQ, OSRL).
    phi: the perturbation's largest move per action dimension (0.05: BCQ, OSRL, the CPQ
      authors).
    lmbda: BCQ's soft clipped double Q weight in the targets (0.75: BCQ, OSRL): reward
      values are lmbda * min + (1 - lmbda) * max over the twins (`soft_clipped_min`); cost
      values, where higher is worse, lmbda * max + (1 - lmbda) * min (`soft_clipped_max`;
      OSRL mixes costs towards the min, the optimistic side).
    beta: the CVAE's KL weight (0.5: BCQ, OSRL).
    actor_learning_rate: Adam step size of xi (1e-3: BCQ and OSRL's config).
    critic_learning_rate: Adam step size of the critics (1e-3: BCQ and OSRL's config).
    cvae_learning_rate: Adam step size of the CVAE (1e-3: BCQ's Adam default, OSRL).
    batch_size: transitions per update (256: as this suite's CPQ, so the agents see the
      same data per update; BCQ uses 100, OSRL 512).
    discount: gamma (0.99: BCQ, OSRL, the CMDP's).
    tau: Polyak rate of the target critics and the target xi (0.005: BCQ, OSRL).
    num_sampled_actions: n candidates per next state in the targets (10: BCQ, OSRL).
    num_eval_actions: candidates per state when the policy acts (10: OSRL's
      sample_action_num; BCQ's select_action uses 100).
  """
  actor_hidden: Tuple[int, ...] = (256, 256)
  critic_hidden: Tuple[int, ...] = (256, 256)
  cvae_hidden: Tuple[int, ...] = (400, 400)
  latent_size: Optional[int] = None
  phi: float = PHI
  lmbda: float = LAMBDA
  beta: float = 0.5
  actor_learning_rate: float = 1e-3
  critic_learning_rate: float = 1e-3
  cvae_learning_rate: float = 1e-3
  batch_size: int = 256
  discount: float = 0.99
  tau: float = 0.005
  num_sampled_actions: int = 10
  num_eval_actions: int = 10

  def check_bcq_fields(self, error: Type[Exception]) -> None:
    """Raises `error` (one line) for the first of BCQ's fields outside its range."""
    config_utils.check(
        self, error, at_least_one=('batch_size', 'num_sampled_actions', 'num_eval_actions'),
        non_negative=('phi',), unit_interval=('lmbda', 'tau', 'discount'),
        widths=('actor_hidden', 'critic_hidden', 'cvae_hidden'))
