"""Networks shared by every agent: MLP torsos, the tanh-Gaussian policy, critic ensembles.

Haiku appears only where networks are built: here, in the core's other network builders
(`cvae.py`, `bcq.py`'s perturbation network, `fqe.py`'s network) and in the agents' own
`networks.py` files. Every network is a pure `hk.Transformed` pair; agents assemble them
in their own `make_networks`. The agents with a tanh-Gaussian actor and reward and cost
critic ensembles (CPQ, BEAR-L, SAC) hold them in one `ActorCriticNetworks`, which CPQ's
and BEAR-L's build with `actor_critic_networks`.

A critic ensemble is a Python loop of independent MLPs (one Haiku module each, named
`{name}_{i}`), stacked on a leading axis; it is not vmapped.
"""

import dataclasses
from typing import Any, NamedTuple, Sequence, Tuple

import haiku as hk
import jax
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_EPS = 1e-6


def mlp(sizes: Sequence[int], name: str = None, activate_final: bool = False) -> hk.Module:
  """A ReLU MLP with variance-scaling initialisation (the usual offline-RL torso)."""
  return hk.nets.MLP(
      list(sizes), w_init=hk.initializers.VarianceScaling(1.0, 'fan_avg', 'uniform'),
      activation=jax.nn.relu, activate_final=activate_final, name=name)


class GaussianParams(NamedTuple):
  """Mean and log standard deviation of a diagonal Gaussian before the tanh."""
  mean: jnp.ndarray
  log_std: jnp.ndarray


def policy_network(action_size: int, hidden: Sequence[int] = (256, 256)) -> hk.Transformed:
  """obs -> GaussianParams of a tanh-squashed diagonal Gaussian policy."""

  def forward(obs):
    h = mlp(hidden, name='policy_torso', activate_final=True)(obs)
    out = hk.Linear(2 * action_size, w_init=hk.initializers.VarianceScaling(1e-4),
                    name='policy_head')(h)
    mean, log_std = jnp.split(out, 2, axis=-1)
    # Soft clamp keeps gradients alive near the bounds.
    log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
    return GaussianParams(mean, log_std)

  return hk.without_apply_rng(hk.transform(forward))


def tanh_gaussian_sample(params: GaussianParams, key) -> Tuple[jnp.ndarray, jnp.ndarray]:
  """A reparameterised sample of tanh(N(mean, std)) and its log-probability."""
  std = jnp.exp(params.log_std)
  noise = jax.random.normal(key, params.mean.shape, params.mean.dtype)
  pre_tanh = params.mean + std * noise
  action = jnp.tanh(pre_tanh)
  log_prob = jnp.sum(
      -0.5 * noise**2 - params.log_std - 0.5 * jnp.log(2 * jnp.pi)
      # log|d tanh(u)/du| = log(1 - tanh(u)^2), in its numerically stable form.
      - 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh)), axis=-1)
  return action, log_prob


def tanh_gaussian_mode(params: GaussianParams) -> jnp.ndarray:
  """The deterministic action tanh(mean)."""
  return jnp.tanh(params.mean)


def tanh_gaussian_log_prob(params: GaussianParams, action: jnp.ndarray) -> jnp.ndarray:
  """log pi(action) for an action in (-1, 1) (clipped away from the bounds)."""
  action = jnp.clip(action, -1.0 + _EPS, 1.0 - _EPS)
  pre_tanh = jnp.arctanh(action)
  std = jnp.exp(params.log_std)
  noise = (pre_tanh - params.mean) / std
  return jnp.sum(
      -0.5 * noise**2 - params.log_std - 0.5 * jnp.log(2 * jnp.pi)
      - jnp.log(1.0 - action**2 + _EPS), axis=-1)


def tanh_gaussian_nll(params: GaussianParams, action: jnp.ndarray,
                      action_clip: float) -> jnp.ndarray:
  """-E[log pi(a | s)] of a tanh-Gaussian (behaviour cloning), data actions clipped to
  +-(1 - action_clip) so that saturated actions keep a finite log-likelihood."""
  bound = 1.0 - action_clip
  return -jnp.mean(tanh_gaussian_log_prob(params, jnp.clip(action, -bound, bound)))


def critic_ensemble(num_critics: int, hidden: Sequence[int] = (256, 256),
                    name: str = 'critic') -> hk.Transformed:
  """(obs, action) -> Q-values of shape [num_critics, batch], independent heads."""

  def forward(obs, action):
    x = jnp.concatenate([obs, action], axis=-1)
    qs = [mlp(list(hidden) + [1], name=f'{name}_{i}')(x)[..., 0] for i in range(num_critics)]
    return jnp.stack(qs, axis=0)

  return hk.without_apply_rng(hk.transform(forward))


def multi_action_critic(num_critics: int, hidden: Sequence[int] = (256, 256),
                        name: str = 'critic') -> hk.Transformed:
  """A `critic_ensemble` over many candidate actions per state.

  apply: (params, obs [B, O], action [..., B, A]) -> [num_critics, ..., B]: every action
  of column b is paired with state b (the states are broadcast over the leading axes),
  and all pairs run through the MLPs as one flat batch. With action [B, A] it is the
  plain ensemble. init and the parameters are `critic_ensemble(num_critics, hidden, name)`'s.

  The flat batch gives the same values as the MLPs applied to [..., B, O + A] inputs, but
  its gradients are summed in another order (not bit-identical): CPQ's cost critic, trained
  on n + 1 actions per state, was written with the flat batch.
  """
  ensemble = critic_ensemble(num_critics, hidden, name=name)

  def apply(params, obs, action):
    lead = action.shape[:-1]
    flat_obs = jnp.broadcast_to(obs, lead + obs.shape[-1:]).reshape(-1, obs.shape[-1])
    q = ensemble.apply(params, flat_obs, action.reshape(-1, action.shape[-1]))
    return q.reshape((num_critics,) + lead)

  return hk.Transformed(init=ensemble.init, apply=apply)


def deterministic_actor(action_size: int, hidden: Sequence[int] = (256, 256)) -> hk.Transformed:
  """obs -> tanh(MLP(obs)): a deterministic policy (behaviour cloning)."""

  def forward(obs):
    return jnp.tanh(mlp(list(hidden) + [action_size], name='actor')(obs))

  return hk.without_apply_rng(hk.transform(forward))


def soft_update(target, online, tau: float):
  """Polyak averaging: target <- tau * online + (1 - tau) * target."""
  return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


@dataclasses.dataclass
class ActorCriticNetworks:
  """Pure functions of a tanh-Gaussian actor, reward and cost critic ensembles and a CVAE.

  Attributes:
    policy: obs [B, O] -> GaussianParams (pre-tanh mean, log std).
    reward_critic: (obs [B, O], action [..., B, A]) -> [num_reward_critics, ..., B]; SAC's
      are `critic_ensemble`s, which take one action per state ([B, A]).
    cost_critic: (obs [B, O], action [..., B, A]) -> [num_cost_critics, ..., B], likewise.
    cvae: the conditional VAE over (s, a), a `cpq_acme.learning.cvae.CVAE` (CPQ's OOD
      detector, BEAR-L's behaviour model), or None (SAC has none).
  """
  policy: hk.Transformed
  reward_critic: hk.Transformed
  cost_critic: hk.Transformed
  cvae: Any = None  # Not typed as cvae.CVAE: cvae.py builds on this module.


def actor_critic_networks(action_size: int, hidden: Sequence[int], num_reward_critics: int,
                          num_cost_critics: int, cvae: Any) -> ActorCriticNetworks:
  """A `policy_network` and `multi_action_critic` ensembles of widths `hidden`, with `cvae`.

  Args:
    action_size: A.
    hidden: the widths of the actor and of every critic.
    num_reward_critics: members of the reward critic ensemble ('reward_critic_{i}').
    num_cost_critics: members of the cost critic ensemble ('cost_critic_{i}').
    cvae: the `cpq_acme.learning.cvae.CVAE` the networks carry.
  """
  return ActorCriticNetworks(
      policy=policy_network(action_size, hidden),
      reward_critic=multi_action_critic(num_reward_critics, hidden, name='reward_critic'),
      cost_critic=multi_action_critic(num_cost_critics, hidden, name='cost_critic'),
      cvae=cvae)
