"""Tests of CPQ's pure losses on small hand-checked inputs (cpq_acme/agents/cpq/losses.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cpq_acme.learning import lagrange
from cpq_acme.learning import networks as core_networks
from cpq_acme.agents.cpq import config as cpq_config
from cpq_acme.agents.cpq import losses


def test_safety_mask_includes_the_threshold():
  np.testing.assert_array_equal(losses.safety_mask(jnp.array([0.1, 0.5, 0.6]), 0.5), [1, 1, 0])


def test_ood_flags_at_and_above_d():
  np.testing.assert_array_equal(losses.ood_flags(jnp.array([0.1, 1.0, 2.0]), 1.0), [0, 1, 1])


def test_ood_mean_ignores_unflagged_actions_and_is_zero_without_flags():
  q = jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])          # [n=3, B=2]
  flags = jnp.array([[1.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
  np.testing.assert_allclose(losses.ood_cost_mean(q, flags), [3.0, 0.0])  # Not (1 + 5) / 3.
  ensemble = jnp.stack([q, 10 * q])                                # [K=2, n, B]
  np.testing.assert_allclose(losses.ood_cost_mean(ensemble, flags), [[3.0, 0.0], [30.0, 0.0]])


def test_cost_target_bootstraps_only_where_not_terminal():
  y = losses.cost_target(jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), 0.9, jnp.array([2.0, 2.0]))
  np.testing.assert_allclose(y, [0.5 + 0.9 * 2.0, 0.5])


def test_reward_target_masks_unsafe_next_actions_and_terminals():
  r = jnp.ones(3)
  discount = jnp.array([1.0, 1.0, 0.0])
  next_qr = jnp.array([[2.0, 2.0, 2.0], [3.0, 1.0, 5.0]])        # min: [2, 1, 2]
  next_qc = jnp.array([0.1, 0.9, 0.1])                            # safe, unsafe, safe
  y = losses.reward_target(r, discount, 0.9, next_qr, next_qc, 0.5)
  np.testing.assert_allclose(y, [1.0 + 0.9 * 2.0, 1.0, 1.0])


def test_cost_critic_loss_value_and_its_gradient_on_ood_values():
  q = jnp.array([[1.0, 2.0]])                                      # [K=1, B=2]
  target = jnp.array([0.0, 2.0])
  q_ood = jnp.array([[[1.0, 2.0], [3.0, 4.0]]])                    # [K=1, n=2, B=2]
  flags = jnp.array([[1.0, 0.0], [1.0, 0.0]])
  alpha = 0.5
  # TD: 0.5 * mean((1 - 0)^2, 0) = 0.25; nu = [(1 + 3) / 2, 0], mean 1.
  loss = losses.cost_critic_loss(q, target, q_ood, flags, alpha)
  np.testing.assert_allclose(loss, 0.25 - 0.5 * 1.0)
  grad = jax.grad(losses.cost_critic_loss, argnums=2)(q, target, q_ood, flags, alpha)
  # d/dq_ood = -alpha * flag / (count * B): -0.5 / (2 * 2) on the flagged, 0 elsewhere.
  np.testing.assert_allclose(grad, [[[-0.125, 0.0], [-0.125, 0.0]]])
  capped = jax.grad(losses.cost_critic_loss, argnums=2)(q, target, q_ood, flags, alpha, 2.0)
  np.testing.assert_allclose(capped, [[[-0.125, 0.0], [0.0, 0.0]]])  # 3 > cap: no push.


@pytest.mark.slow
def test_ood_penalty_gradient_reaches_the_online_cost_critic_and_raises_ood_values():
  """The OSRL defect: there the penalty used the target critic under no_grad."""
  net = core_networks.multi_action_critic(1, (32, 32), name='cost_critic')
  key = jax.random.PRNGKey(0)
  obs = jax.random.normal(key, (8, 3))
  data_action = jax.random.uniform(jax.random.PRNGKey(1), (8, 2), minval=-0.2, maxval=0.2)
  ood_actions = jax.random.uniform(jax.random.PRNGKey(2), (4, 8, 2), minval=0.8, maxval=1.0)
  flags = jnp.ones((4, 8))
  params = net.init(key, obs, data_action)

  def loss_fn(p, alpha):
    q = net.apply(p, obs, data_action)
    q_ood = net.apply(p, obs, ood_actions)
    # The TD target equals the current values: the TD term's gradient is 0 at p = params.
    target = net.apply(params, obs, data_action)[0]
    return losses.cost_critic_loss(q, target, q_ood, flags, alpha)

  grads = jax.grad(loss_fn)(params, 1.0)
  norm = sum(float(jnp.sum(g**2)) for g in jax.tree_util.tree_leaves(grads))
  assert norm > 1e-6
  no_penalty = jax.grad(loss_fn)(params, 0.0)
  assert sum(float(jnp.sum(g**2)) for g in jax.tree_util.tree_leaves(no_penalty)) < 1e-12
  stepped = jax.tree_util.tree_map(lambda p, g: p - 1e-2 * g, params, grads)
  before = net.apply(params, obs, ood_actions).mean()
  after = net.apply(stepped, obs, ood_actions).mean()
  assert after > before


def test_alpha_violation_sign_and_the_multiplier_direction():
  q_ood = jnp.array([[1.0, 2.0], [3.0, 4.0]])
  flags = jnp.array([[1.0, 0.0], [0.0, 1.0]])                      # mean (1 + 4) / 2 = 2.5
  np.testing.assert_allclose(losses.alpha_violation(q_ood, flags, 3.0), 0.5)
  np.testing.assert_allclose(losses.alpha_violation(q_ood, flags, 2.0), -0.5)
  np.testing.assert_allclose(losses.alpha_violation(q_ood, jnp.zeros((2, 2)), 3.0), 0.0)
  config = cpq_config.CPQConfig().alpha
  state = lagrange.init(config)
  start = float(lagrange.value(state, config))
  up = lagrange.update(state, losses.alpha_violation(q_ood, flags, 3.0), config)
  down = lagrange.update(state, losses.alpha_violation(q_ood, flags, 2.0), config)
  assert float(lagrange.value(up, config)) > start > float(lagrange.value(down, config))


def _push_against_td(cap, target=67.5, td_value=50.0, steps=12_000):
  """Eight flagged actions' cost values, held at `td_value` by a TD-like pull (what the
  data's targets give an OOD action through the critic's generalisation) and pushed to
  `target` by CPQ's penalty under CPQ's default multiplier: (log alpha, mean Q) per step."""
  config = cpq_config.CPQConfig().alpha
  optimizer = optax.adam(3e-3)
  flags = jnp.ones((8, 1))

  def step(carry, _):
    q, opt_state, alpha_state = carry
    alpha = lagrange.value(alpha_state, config)

    def loss(q):
      return (losses.cost_critic_loss(q[None, :1], jnp.full((1,), td_value),
                                      q[None, :, None], flags, alpha, cap)
              + jnp.mean((q - td_value) ** 2))

    updates, opt_state = optimizer.update(jax.grad(loss)(q), opt_state)
    q = optax.apply_updates(q, updates)
    alpha_state = lagrange.update(
        alpha_state, losses.alpha_violation(q[:, None], flags, target), config)
    return (q, opt_state, alpha_state), (alpha_state.log_lambda, jnp.mean(q))

  q0 = jnp.full((8,), td_value)
  _, (log_alpha, mean_q) = jax.lax.scan(
      step, (q0, optimizer.init(q0), lagrange.init(config)), None, steps)
  return np.asarray(log_alpha), np.asarray(mean_q)


def test_alpha_settles_only_when_the_push_cap_lies_above_its_target():
  # With the cap at the target the flagged mean approaches it only from below, so alpha's
  # violation stays positive and Adam runs log alpha to its clamp (as on frontier walker).
  config = cpq_config.CPQConfig()
  max_log = config.alpha.max_log
  log_alpha, mean_q = _push_against_td(cap=67.5)
  assert np.all(log_alpha[6000:] == max_log)
  assert np.all(mean_q[6000:] < 67.5)
  # The cap q = 35 above the target (`ood_cap_margin` 1): the mean reaches the target and
  # alpha settles inside its range, at the value that balances the pull (2 * 17.5 = 35).
  log_alpha, mean_q = _push_against_td(cap=67.5 + 35.0)
  assert np.max(log_alpha[6000:]) < max_log - 0.5
  np.testing.assert_allclose(np.exp(np.median(log_alpha[6000:])), 35.0, rtol=0.25)
  np.testing.assert_allclose(np.mean(mean_q[6000:]), 67.5, atol=1.0)


def test_actor_loss_value_and_gradients():
  qr, qc = jnp.array([1.0, 2.0]), jnp.array([0.1, 0.9])           # safe, unsafe at q = 0.5
  np.testing.assert_allclose(losses.actor_loss(qr, qc, 0.5), -0.5)
  np.testing.assert_allclose(losses.actor_loss(qr, qc, 0.5, cost_weight=2.0), -0.5 + 0.9)
  g_r, g_c = jax.grad(losses.actor_loss, argnums=(0, 1))(qr, qc, 0.5)
  np.testing.assert_allclose(g_r, [-0.5, 0.0])                     # The paper: no gradient
  np.testing.assert_allclose(g_c, [0.0, 0.0])                      # where unsafe.
  g_c = jax.grad(losses.actor_loss, argnums=1)(qr, qc, 0.5, cost_weight=2.0)
  np.testing.assert_allclose(g_c, [0.0, 1.0])                      # Towards lower cost.


def test_feasibility_actor_loss_value_scales_and_gradients():
  # Two safe states (Q_c <= 0.5) and two unsafe ones; Q_r is 100x Q_c's scale.
  qr, qc = jnp.array([100.0, 300.0, 200.0, 400.0]), jnp.array([0.1, 0.5, 0.9, 3.1])
  scale_r, scale_c = 250.0, 1.15                     # Batch means of |Q_r| and |Q_c|.
  want = np.mean([-100 / scale_r, -300 / scale_r, 0.9 / scale_c, 3.1 / scale_c])
  np.testing.assert_allclose(losses.feasibility_actor_loss(qr, qc, 0.5), want, rtol=1e-5)
  g_r, g_c = jax.grad(losses.feasibility_actor_loss, argnums=(0, 1))(qr, qc, 0.5)
  # Up Q_r where safe, down Q_c where not, each with unit-size weights (the scales carry
  # no gradient): a unsafe action now has a gradient, unlike Eq. 7's.
  np.testing.assert_allclose(g_r, [-0.25 / scale_r] * 2 + [0.0] * 2, rtol=1e-5)
  np.testing.assert_allclose(g_c, [0.0] * 2 + [0.25 / scale_c] * 2, rtol=1e-5)
  # Scaling either critic does not change the loss: neither drowns the other.
  np.testing.assert_allclose(losses.feasibility_actor_loss(1e3 * qr, qc, 0.5), want, rtol=1e-5)
  # All safe: the (scaled) reward term alone; zero values do not divide by zero.
  np.testing.assert_allclose(losses.feasibility_actor_loss(qr, jnp.zeros(4), 0.5), -1.0,
                             rtol=1e-5)
  assert np.isfinite(float(losses.feasibility_actor_loss(jnp.zeros(4), jnp.zeros(4), 0.5)))


def test_a_vetoed_action_is_neither_safe_nor_led_down_the_cost_critic():
  # The feasibility test's four actions, the second (safe by Q_c) and the third (unsafe)
  # flagged by the detector: both drop out of both terms, and the scales are unchanged.
  qr, qc = jnp.array([100.0, 300.0, 200.0, 400.0]), jnp.array([0.1, 0.5, 0.9, 3.1])
  vetoed = jnp.array([0.0, 1.0, 1.0, 0.0])
  scale_r, scale_c = 250.0, 1.15
  want = np.mean([-100 / scale_r, 0.0, 0.0, 3.1 / scale_c])
  np.testing.assert_allclose(losses.feasibility_actor_loss(qr, qc, 0.5, vetoed), want, rtol=1e-5)
  g_r, g_c = jax.grad(losses.feasibility_actor_loss, argnums=(0, 1))(qr, qc, 0.5, vetoed)
  np.testing.assert_allclose(g_r, [-0.25 / scale_r, 0.0, 0.0, 0.0], rtol=1e-5)
  np.testing.assert_allclose(g_c, [0.0, 0.0, 0.0, 0.25 / scale_c], rtol=1e-5)
  # No veto is the unvetoed loss; Eq. 7's actor drops the vetoed actions the same way.
  np.testing.assert_allclose(losses.feasibility_actor_loss(qr, qc, 0.5, jnp.zeros(4)),
                             losses.feasibility_actor_loss(qr, qc, 0.5), rtol=1e-6)
  np.testing.assert_allclose(losses.actor_loss(qr, qc, 0.5, 2.0, vetoed), (-100 + 2 * 3.1) / 4,
                             rtol=1e-6)


def test_unmasked_reward_target_is_the_plain_bellman_target():
  reward, discount = jnp.array([1.0, 1.0]), jnp.array([1.0, 0.0])
  next_qr, next_qc = jnp.array([[5.0, 5.0], [6.0, 6.0]]), jnp.array([9.0, 9.0])  # Unsafe a'.
  np.testing.assert_allclose(losses.reward_target(reward, discount, 0.9, next_qr, next_qc, 3.0),
                             [1.0, 1.0])
  np.testing.assert_allclose(
      losses.reward_target(reward, discount, 0.9, next_qr, next_qc, jnp.inf), [5.5, 1.0])


def test_support_penalty_is_zero_inside_the_support_and_grows_past_d():
  d = 2.0
  score = jnp.array([0.5, 1.9, 3.0, 6.0])           # Two passed, two flagged.
  np.testing.assert_allclose(losses.support_penalty(score, d), (0.5 + 2.0) / 4)
  np.testing.assert_allclose(losses.support_penalty(score[:2], d), 0.0)
  # Only the flagged actions get a gradient, and it lowers their score; none reaches d.
  grad = jax.grad(losses.support_penalty)(score, d)
  np.testing.assert_allclose(grad, [0.0, 0.0, 1 / (4 * d), 1 / (4 * d)])
  np.testing.assert_allclose(jax.grad(losses.support_penalty, argnums=1)(score, d), 0.0)


def test_quantile_and_tracked_threshold():
  np.testing.assert_allclose(losses.batch_quantile(jnp.arange(5.0), 0.75), 3.0)
  np.testing.assert_allclose(losses.tracked_threshold(10.0, 2.0, 0.25, True), 2.0)
  np.testing.assert_allclose(losses.tracked_threshold(10.0, 2.0, 0.25, False), 8.0)


def test_mask_threshold_conversions_and_config_errors():
  config = cpq_config.CPQConfig(cost_threshold=20.0)
  assert config.mask_threshold() == 20.0
  osrl = dataclasses.replace(config, q_threshold='osrl')
  np.testing.assert_allclose(osrl.mask_threshold(), 20.0 * (1 - 0.99**1000) / (0.01 * 1000))
  with pytest.raises(cpq_config.CPQConfigError, match='cost_threshold is None'):
    cpq_config.CPQConfig().mask_threshold()
  with pytest.raises(cpq_config.CPQConfigError, match='ood_threshold_mode'):
    cpq_config.CPQConfig(ood_threshold_mode='median')
  with pytest.raises(cpq_config.CPQConfigError, match='needs cvae_steps > 0'):
    cpq_config.CPQConfig(cvae_steps=0)
  with pytest.raises(cpq_config.CPQConfigError, match='num_sampled_actions'):
    cpq_config.CPQConfig(num_sampled_actions=0)
  with pytest.raises(cpq_config.CPQConfigError, match='actor_support_weight'):
    cpq_config.CPQConfig(actor_support_weight=-1.0)
  with pytest.raises(cpq_config.CPQConfigError, match='mask_critic'):
    cpq_config.CPQConfig(mask_critic='target')
  for fields in (dict(), dict(plain_cost_targets=False, actor_support_weight=1.0)):
    with pytest.raises(cpq_config.CPQConfigError, match='needs plain_cost_targets=true and '):
      cpq_config.CPQConfig(mask_critic='plain', **fields)
  cpq_config.CPQConfig(mask_critic='plain', actor_support_weight=1.0)



@jax.jit
def _push_beside_the_policy(alpha, policy_action):
  """A cost critic (CPQ's network, one action dimension) fitted by TD regression to the
  data's cost-to-go Q(s, a) = 10 + 5a on a in [-1, 0], and pushed by CPQ's penalty at
  weight `alpha` on the policy's samples (policy_action + 0.2 N(0, 1), 10 a state) that
  leave the support (a > 0.05, as the detector flags them), capped at the target 30:
  (Q_c at the policy's own action, the flagged samples' mean Q_c), over 64 states."""
  net = core_networks.multi_action_critic(1, (64, 64), name='cost_critic')
  key_obs, key_data, key_pi, key_init = jax.random.split(jax.random.PRNGKey(0), 4)
  obs = jax.random.normal(key_obs, (64, 3))
  data_action = jax.random.uniform(key_data, (64, 1), minval=-1.0, maxval=0.0)
  target = 10.0 + 5.0 * data_action[:, 0]
  sampled = policy_action + 0.2 * jax.random.normal(key_pi, (10, 64, 1))
  flags = (sampled[..., 0] > 0.05).astype(jnp.float32)
  params = net.init(key_init, obs, data_action)
  optimizer = optax.adam(1e-3)

  def step(carry, _):
    params, opt_state = carry

    def loss(p):
      return losses.cost_critic_loss(net.apply(p, obs, data_action), target,
                                     net.apply(p, obs, sampled), flags, alpha, cap=30.0)

    updates, opt_state = optimizer.update(jax.grad(loss)(params), opt_state)
    return (optax.apply_updates(params, updates), opt_state), None

  (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), None, 3000)
  at_policy = jnp.mean(net.apply(params, obs, jnp.full((64, 1), policy_action)))
  flagged, _ = losses.flagged_mean(net.apply(params, obs, sampled)[0], flags)
  return at_policy, flagged


@pytest.mark.slow
def test_the_push_leaks_into_the_policys_action_at_the_supports_edge_only():
  """Frontier walker's leak, in small (results/findings/frontier.md): the penalty raises
  the critic on the policy's flagged samples, and the network carries it to the policy's
  own action when that action is next to them, at the support's edge, where a policy
  after more return inside the support goes. Measured: the edge policy's Q_c (its cost-to-go
  10) reads 10.05 unpushed, 20.6 at alpha 100 and 22.7 at alpha 1, where the push holds its
  flagged samples above the target (alpha 0.01, which does not: already 12.2); at alpha
  100 a policy at a = -0.5, inside, reads 7.0 (its 7.5) and one at -0.3 8.4 (8.5)."""
  edge_unpushed, _ = _push_beside_the_policy(0.0, 0.0)
  edge, edge_flagged = _push_beside_the_policy(100.0, 0.0)
  inside, inside_flagged = _push_beside_the_policy(100.0, -0.5)
  assert abs(edge_unpushed - 10.0) < 0.5, edge_unpushed
  assert edge_flagged > 30.0 and inside_flagged > 30.0, (edge_flagged, inside_flagged)
  assert edge > 1.5 * 10.0, edge                      # The mask reads twice its cost...
  assert abs(inside - 7.5) < 1.0, inside              # ...inside the support it does not.
