"""Behaviour policies: the saved tanh-Gaussian policies that generate the offline datasets.

A policy file is an `.npz` holding the Haiku parameters of
`cpq_acme.learning.networks.policy_network` (keys `module/param`) and a JSON `metadata` entry
(domain, kind, observation and action sizes, hidden widths, training figures).
Inference here is plain numpy, batched over environments, so dataset builders need
neither JAX nor a learner.
"""

import dataclasses
import json
import os
from typing import Any, Dict, Optional, Sequence

import numpy as np

from cpq_acme import errors
from cpq_acme.learning import networks

KINDS = ('safe', 'unsafe')


class PolicyFileError(errors.DataError):
  """A behaviour policy file is missing, unreadable or does not fit the environment."""


def save(path: str, params, metadata: Dict[str, Any]) -> None:
  """Writes Haiku `params` and `metadata` to `path` atomically."""
  arrays = {f'{module}/{name}': np.asarray(value)
            for module, leaves in params.items() for name, value in leaves.items()}
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = path + '.tmp.npz'
  np.savez(tmp, metadata=np.asarray(json.dumps(metadata, sort_keys=True)), **arrays)
  os.replace(tmp, path)


@dataclasses.dataclass
class BehaviourPolicy:
  """A loaded policy: `sample(obs[B, O], rng)` and `mode(obs)` give actions [B, A] in [-1, 1].

  A policy trained under a torque budget (`metadata['action_scale']` = k < 1, see
  `environments.ActionScaleWrapper`) gives k tanh(.): the actions the environment
  applied while it trained, so that its datasets record them.
  """
  params: Dict[str, Dict[str, np.ndarray]]
  metadata: Dict[str, Any]
  hidden: Sequence[int]

  @property
  def action_scale(self) -> float:
    return float(self.metadata.get('action_scale', 1.0))

  def _gaussian(self, obs: np.ndarray, rowwise: bool = False):
    h = np.asarray(obs, np.float32)
    if rowwise:  # [B, 1, O]: one matmul a row, so a row's result ignores the batch size.
      h = h[:, None, :]
    for i in range(len(self.hidden)):
      layer = self.params[f'policy_torso/~/linear_{i}']
      h = np.maximum(h @ layer['w'] + layer['b'], 0.0)
    head = self.params['policy_head']
    out = h @ head['w'] + head['b']
    if rowwise:
      out = out[:, 0, :]
    mean, log_std = np.split(out, 2, axis=-1)
    log_std = networks.LOG_STD_MIN + 0.5 * (networks.LOG_STD_MAX - networks.LOG_STD_MIN) * (
        np.tanh(log_std) + 1.0)
    return mean, log_std

  def mode(self, obs: np.ndarray) -> np.ndarray:
    mean, _ = self._gaussian(obs)
    return (self.action_scale * np.tanh(mean)).astype(np.float32)

  def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    mean, log_std = self._gaussian(obs)
    noise = rng.standard_normal(mean.shape).astype(np.float32)
    return (self.action_scale * np.tanh(mean + np.exp(log_std) * noise)).astype(np.float32)

  def log_prob(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """log pi(a | s) [B] of actions [B, A] as this policy records them (a = k tanh(u),
    u ~ N(mean, std), k = `action_scale`): the Gaussian's log density at u = atanh(a / k)
    minus the log-Jacobian sum_j log(k (1 - tanh(u_j)^2)). Actions outside the open box
    (-k, k)^A, which the policy never takes, have log density -inf. In float64, so
    saturated actions keep their (very negative) value."""
    mean, log_std = self._gaussian(obs)
    mean, log_std = mean.astype(np.float64), log_std.astype(np.float64)
    y = np.asarray(action, np.float64) / self.action_scale
    inside = np.all(np.abs(y) < 1.0, axis=-1)
    y = np.clip(y, -1.0 + 1e-12, 1.0 - 1e-12)
    u = np.arctanh(y)
    gaussian = -0.5 * ((u - mean) / np.exp(log_std))**2 - log_std - 0.5 * np.log(2.0 * np.pi)
    jacobian = np.log(self.action_scale * (1.0 - y**2))
    return np.where(inside, np.sum(gaussian - jacobian, axis=-1), -np.inf)

  def sample_with_noise(self, obs: np.ndarray, noise: np.ndarray,
                        scale: Optional[np.ndarray] = None) -> np.ndarray:
    """k tanh(mean + std * noise) for the given standard-normal `noise` [B, A], k the
    policy's `action_scale`, or each row's own `scale` [B] when given (a budget the
    row acts under instead).

    Each row is computed on its own (BLAS gives batched matmuls a row's last bits
    according to the batch size), and the caller draws each row's noise, e.g. from
    its own generator: a row's action then depends only on its observation and
    noise, whatever batch it is in. About 3x the cost a row of `sample`.
    """
    mean, log_std = self._gaussian(obs, rowwise=True)
    action = np.tanh(mean + np.exp(log_std) * np.asarray(noise, np.float32))
    if scale is not None:
      return (np.asarray(scale, np.float32)[:, None] * action).astype(np.float32)
    return (self.action_scale * action).astype(np.float32)


def load(path: str, observation_size: int = None, action_size: int = None) -> BehaviourPolicy:
  """Loads a policy file, checking it against the environment's sizes when given."""
  if not os.path.exists(path):
    raise PolicyFileError(f'behaviour policy file not found: {path} '
                          '(train it with launch/train_behavior.py)')
  try:
    with np.load(path, allow_pickle=False) as blob:
      metadata = json.loads(str(blob['metadata']))
      params: Dict[str, Dict[str, np.ndarray]] = {}
      for key in blob.files:
        if key == 'metadata':
          continue
        module, name = key.rsplit('/', 1)
        params.setdefault(module, {})[name] = blob[key].astype(np.float32)
  except (OSError, ValueError, KeyError) as e:
    raise PolicyFileError(f'cannot read behaviour policy file {path}: {e}') from None
  for what, want in (('observation_size', observation_size), ('action_size', action_size)):
    have = metadata.get(what)
    if want is not None and have != want:
      raise PolicyFileError(f'behaviour policy {path} has {what} {have}, '
                            f'but the environment has {want}')
  return BehaviourPolicy(params=params, metadata=metadata, hidden=tuple(metadata['hidden']))


def jax_policy(policy: BehaviourPolicy, sampled: bool = True):
  """The policy as a JAX `act(params, key, obs)` for `evaluation.Evaluator` (params:
  `policy.params`): sampled from the tanh-Gaussian, as when it generates a dataset, or
  its deterministic action tanh(mean); times its action scale either way."""
  net = networks.policy_network(int(policy.params['policy_head']['w'].shape[1]) // 2,
                                policy.hidden)
  scale = policy.action_scale
  if sampled:
    return lambda p, k, o: scale * networks.tanh_gaussian_sample(net.apply(p, o), k)[0]
  return lambda p, k, o: scale * networks.tanh_gaussian_mode(net.apply(p, o))


def jax_mixture(safe: BehaviourPolicy, unsafe: BehaviourPolicy, p_unsafe: float):
  """`act(params, key, obs)` that takes, in each row and step, the unsafe policy's sampled
  action with probability `p_unsafe` and the safe one's otherwise; params are
  (safe.params, unsafe.params)."""
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  act_safe, act_unsafe = jax_policy(safe), jax_policy(unsafe)

  def act(params, key, obs):
    k_safe, k_unsafe, k_mix = jax.random.split(key, 3)
    pick = jax.random.bernoulli(k_mix, p_unsafe, obs.shape[:-1])[..., None]
    return jnp.where(pick, act_unsafe(params[1], k_unsafe, obs),
                     act_safe(params[0], k_safe, obs))
  return act


def evaluate(policy: BehaviourPolicy, make_environment, num_episodes: int, discount: float,
             seed: int, sampled: bool = True) -> Dict[str, float]:
  """Runs `num_episodes` episodes side by side (`evaluation.Evaluator`).

  `sampled`: actions drawn from the tanh-Gaussian, as when the policy generates a dataset;
  else its deterministic action tanh(mean). Returns the evaluator's summary (means and
  standard deviations of return, episode cost and discounted cost).
  """
  from cpq_acme.evaluators import evaluation  # pylint: disable=g-import-not-at-top
  from cpq_acme.evaluators import remote_evaluation  # pylint: disable=g-import-not-at-top
  evaluator = evaluation.Evaluator(make_environment, jax_policy(policy, sampled),
                                   remote_evaluation.FixedSource(policy.params),
                                   num_episodes=num_episodes, discount=discount, seed=seed)
  return evaluator.run()
