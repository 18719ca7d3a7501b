"""Fitted Q Evaluation (cpq_acme/learning/fqe.py): targets, loss, and values of a known problem.

The problem: a 1-D state s ~ U(-1, 1), data actions a ~ U(-1, 1), reward a + 0.5, cost
a^2, next state s' ~ U(-1, 1) independent of (s, a), and s' terminal with probability
0.2. For the policy pi(s) = 0.8 s, E_s[r(pi(s))] = 0.5 and E_s[c(pi(s))] = 0.64 / 3, so
the dataset-state value is E[x] / (1 - 0.8 gamma): with gamma = 0.5, V_r = 0.8333 and
V_c = 0.3556.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cpq_acme.learning import fqe
from cpq_acme.learning import learning_utils
from cpq_acme import types

GAMMA = 0.5
V_REWARD = 0.5 / (1 - 0.8 * GAMMA)
V_COST = (0.64 / 3) / (1 - 0.8 * GAMMA)
CALLS = 12


def _iterator(batch, seed=0, terminal=0.2):
  rng = np.random.default_rng(seed)
  while True:
    obs = rng.uniform(-1, 1, (batch, 1)).astype(np.float32)
    act = rng.uniform(-1, 1, (batch, 1)).astype(np.float32)
    disc = (rng.uniform(size=batch) >= terminal).astype(np.float32)
    yield types.Transition(obs, act, act[:, 0] + 0.5, act[:, 0]**2, disc,
                           rng.uniform(-1, 1, (batch, 1)).astype(np.float32))


def _policy(params, key, obs):
  del key
  return params['gain'] * obs


def test_targets_bootstrap_except_at_terminals():
  signal = jnp.array([[1.0, 2.0], [0.5, 0.25]])
  next_q = jnp.array([[10.0, 10.0], [4.0, 4.0]])
  y = fqe.targets(signal, jnp.array([1.0, 0.0]), 0.9, next_q)
  np.testing.assert_allclose(y, [[10.0, 2.0], [4.1, 0.25]], rtol=1e-6)


def test_loss_is_zero_at_the_target_and_has_no_target_gradient():
  q = jnp.array([[1.0, 2.0]])
  assert float(fqe.loss(q, q)) == 0.0
  assert float(fqe.loss(q + 1.0, q)) == pytest.approx(0.5)
  grad_target = jax.grad(lambda t: fqe.loss(q, t))(q + 1.0)
  np.testing.assert_array_equal(grad_target, 0.0)
  np.testing.assert_allclose(fqe.dataset_value(jnp.array([[1.0, 3.0], [2.0, 2.0]])), [2.0, 2.0])


def _evaluate(gain: float, seed: int, calls: int = CALLS, updates_per_call: int = 50,
              gamma: float = GAMMA, tau: float = 0.05, learning_rate: float = 3e-3,
              hidden=(32, 32), estimate_rate: float = 0.05, terminal: float = 0.2):
  """FQE of pi(s) = gain * s: `calls` jitted scans of `make_update_step`; the final state."""
  network = fqe.make_network(hidden)
  optimizer = optax.adam(learning_rate)
  update = fqe.make_update_step(network, _policy, optimizer, gamma, tau=tau,
                                estimate_rate=estimate_rate)
  params = {'gain': jnp.asarray(gain)}

  scan = fqe.make_scanned_evaluation(update, params)
  key, k_init = jax.random.split(jax.random.PRNGKey(seed))
  carry = (fqe.init(network, optimizer, 1, 1, k_init), key)
  iterator = _iterator(256 * updates_per_call, seed, terminal)
  for _ in range(calls):
    carry, metrics = scan(carry, learning_utils.stack_batches(next(iterator), updates_per_call))
  return carry[0], metrics


def test_fqe_recovers_known_values():
  state, metrics = _evaluate(gain=0.8, seed=0)
  reward, cost = (float(v) for v in state.estimate)
  assert reward == pytest.approx(V_REWARD, abs=0.03), (reward, cost)
  assert cost == pytest.approx(V_COST, abs=0.03), (reward, cost)
  assert float(metrics['fqe_cost_value']) == pytest.approx(cost)
  assert float(metrics['fqe_reward_value']) == pytest.approx(reward)
  assert int(state.steps) == CALLS * 50


def test_fqe_evaluates_the_given_policy_not_the_data():
  # pi(s) = 0 has cost 0 and reward value 0.5 / (1 - 0.8 gamma) whatever the data did.
  state, _ = _evaluate(gain=0.0, seed=2)
  reward, cost = (float(v) for v in state.estimate)
  assert cost == pytest.approx(0.0, abs=0.03), (reward, cost)
  assert reward == pytest.approx(V_REWARD, abs=0.03), (reward, cost)


@pytest.mark.slow
def test_cbpl_fqe_settles_within_its_phase_at_the_cmdp_discount():
  """CBPL's FQE (its default rates, gamma = 0.99, no terminals: values 100x the per-step
  mean) reaches its fixed point within one round's FQE phase of the grid's 100k schedule,
  from scratch. A soft target approaches it with a time constant of ~1 / (tau (1 - gamma))
  updates: at the earlier tau = 0.005 that is 20k, and the phase read ~10% of the value
  (measured when tau was raised; the default's figure below is what guards it)."""
  from cpq_acme.agents.cbpl import config as cbpl_config
  config = cbpl_config.CBPLConfig(cost_threshold=25.0)
  steps = int(cbpl_config.scaled_schedule(100_000)['fqe_steps'])
  settings = dict(seed=0, calls=steps // 50, gamma=config.discount,
                  learning_rate=config.fqe_learning_rate, hidden=config.fqe_hidden,
                  estimate_rate=config.fqe_estimate_rate, terminal=0.0)
  want = np.array([0.5, 0.64 / 3]) / (1 - config.discount)  # [50, 21.3]
  state, _ = _evaluate(gain=0.8, tau=config.fqe_tau, **settings)
  np.testing.assert_allclose(np.asarray(state.estimate), want, rtol=0.05)
