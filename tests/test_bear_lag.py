"""BEAR-Lagrangian: its pure losses, and learning the tiny CMDP (tests/tiny_cmdp.py) safely.

The learning test gives the agent the limit 0.27 on E_s[Q_c(s, pi(s))], a margin under
the tiny CMDP's THRESHOLD (0.3): a Lagrangian method settles on the boundary of the limit
it is given, within the noise of its multiplier. The MMD threshold is 0.1 there: with
BEAR's 0.05 and the Gaussian kernel of sigma 20 (almost a match of the means of the
pre-tanh actions), no policy of the tiny CMDP is both within the support constraint of
the mixed data (mean cost 0.5) and within the cost limit, and the two multipliers fight.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tiny_cmdp
from cpq_acme.utils import checkpointing
from cpq_acme.learning import critics
from cpq_acme.learning import lagrange
from cpq_acme.agents import bear_lag
from cpq_acme.agents.bear_lag import losses

CALLS = 16
UPDATES = 50


@pytest.mark.parametrize('kernel', ['gaussian', 'laplacian'])
def test_mmd_is_zero_for_identical_samples_and_grows_with_shift(kernel):
  x = jax.random.normal(jax.random.PRNGKey(0), (5, 3, 2))
  same = losses.mmd(x, x, kernel, sigma=1.0)
  assert same.shape == (3,)
  np.testing.assert_allclose(same, 1e-3, atol=1e-4)  # sqrt(0 + 1e-6)
  shifted = [float(jnp.mean(losses.mmd(x, x + d, kernel, sigma=1.0))) for d in (0.5, 1.0, 3.0)]
  assert 0.1 < shifted[0] < shifted[1] < shifted[2]
  np.testing.assert_allclose(losses.mmd(x, x + 1.0, kernel, 1.0),
                             losses.mmd(x + 1.0, x, kernel, 1.0), rtol=1e-6)
  # A wider kernel sees the same shift as a smaller discrepancy.
  assert float(jnp.mean(losses.mmd(x, x + 1.0, kernel, sigma=20.0))) < shifted[1]


def test_the_default_support_constraint_admits_a_shift_of_0_09_a_dimension():
  """The scale of BEAR's MMD ball at the defaults (Gaussian kernel, sigma 20, epsilon 0.05):
  between two deterministic action distributions (every sample the same) in walker's 6
  dimensions, MMD = sqrt(2 (1 - exp(-6 d^2 / (2 sigma)))) for a shift d a dimension (pre-tanh),
  which reaches epsilon only at d = 0.091, a third of the safe walker behaviour's mean |a|
  (0.26; results/findings/baselines.md, "BEAR-L on walker"), and the warm-up's 0.068 at
  d = 0.124."""
  config = bear_lag.BEARLagConfig()
  data = jnp.zeros((config.num_mmd_samples, 1, 6))
  def ball(d):
    return float(losses.mmd(data + d, data, config.kernel, config.mmd_sigma)[0])
  edge = np.sqrt(-np.log(1.0 - config.mmd_threshold ** 2 / 2.0) * 2.0 * config.mmd_sigma / 6.0)
  assert edge == pytest.approx(0.091, abs=5e-4)
  assert ball(edge) == pytest.approx(config.mmd_threshold, rel=0.01)  # sqrt(+ 1e-6): 1%.
  assert ball(0.124) == pytest.approx(0.068, abs=1e-3)
  assert ball(0.5 * edge) < config.mmd_threshold < ball(1.5 * edge)


def test_pre_tanh_inverts_tanh_and_stays_finite_at_the_bounds():
  raw = jnp.array([-2.0, -0.3, 0.0, 1.5])
  np.testing.assert_allclose(losses.pre_tanh(jnp.tanh(raw)), raw, atol=1e-4)
  assert np.all(np.isfinite(losses.pre_tanh(jnp.array([-1.0, 1.0]))))


def test_next_values_selection():
  q_r = jnp.array([[1.0, 5.0], [3.0, 4.0]])   # [n=2 samples, B=2]
  q_c = jnp.array([[0.0, 9.0], [2.0, 1.0]])
  # lambda = 0: BEAR's max over samples; the cost value is read at the same sample.
  vr, vc = losses.next_values(q_r, q_c, 0.0, 'lagrangian')
  np.testing.assert_allclose(vr, [3.0, 5.0])
  np.testing.assert_allclose(vc, [2.0, 9.0])
  # A large lambda picks the cheap sample.
  vr, vc = losses.next_values(q_r, q_c, 10.0, 'lagrangian')
  np.testing.assert_allclose(vr, [1.0, 4.0])
  np.testing.assert_allclose(vc, [0.0, 1.0])
  vr, vc = losses.next_values(q_r, q_c, 10.0, 'independent')
  np.testing.assert_allclose(vr, [3.0, 5.0])
  np.testing.assert_allclose(vc, [2.0, 9.0])


def test_targets_do_not_bootstrap_at_terminals():
  vr, vc = losses.next_values(jnp.full((3, 2), 7.0), jnp.full((3, 2), 4.0), 1.0)
  y_r = critics.td_target(jnp.array([1.0, 1.0]), jnp.array([1.0, 0.0]), 0.99, vr)
  y_c = critics.td_target(jnp.array([0.5, 0.5]), jnp.array([1.0, 0.0]), 0.99, vc)
  np.testing.assert_allclose(y_r, [1.0 + 0.99 * 7.0, 1.0], rtol=1e-6)
  np.testing.assert_allclose(y_c, [0.5 + 0.99 * 4.0, 0.5], rtol=1e-6)


def test_actor_loss_terms_and_warm_start():
  qr, qc, mmd = jnp.array([2.0, 4.0]), jnp.array([1.0, 3.0]), jnp.array([0.1, 0.3])
  assert float(losses.actor_loss(qr, qc, mmd, 2.0, 0.5)) == pytest.approx(-3.0 + 1.0 + 0.4)
  # During the warm start the reward value gets no gradient; the penalties keep theirs.
  grads = jax.grad(losses.actor_loss, argnums=(0, 1, 2))(qr, qc, mmd, 2.0, 0.5, 0.0)
  np.testing.assert_array_equal(grads[0], 0.0)
  np.testing.assert_allclose(grads[1], [0.25, 0.25])
  np.testing.assert_allclose(grads[2], [1.0, 1.0])


def test_the_normalised_actor_keeps_the_mmd_terms_weight_as_lambda_grows():
  qr, qc, mmd = jnp.array([2.0, 4.0]), jnp.array([1.0, 3.0]), jnp.array([0.1, 0.3])
  # (-3 + 0.5 * 2) / 1.5 + 2 * 0.2: only the value term is divided.
  assert float(losses.actor_loss(qr, qc, mmd, 2.0, 0.5, normalise=True)) == pytest.approx(
      (-3.0 + 1.0) / 1.5 + 0.4)
  # The gradient's ratio of cost to MMD grows with lambda unnormalised, and is bounded
  # normalised: what keeps a large lambda from buying its way off the data's support.
  def ratio(multiplier, normalise):
    g_cost, g_mmd = jax.grad(losses.actor_loss, argnums=(1, 2))(
        qr, qc, mmd, 100.0, multiplier, 1.0, normalise)
    return float(g_cost[0] / g_mmd[0])
  assert ratio(1000.0, False) == pytest.approx(10.0) and ratio(10.0, False) == pytest.approx(0.1)
  assert ratio(1000.0, True) == pytest.approx(1000.0 / 1001.0 / 100.0, rel=1e-5)
  assert ratio(1000.0, True) < 0.01 + 1e-9


def test_multipliers_move_in_the_right_directions():
  config = lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=0.1)
  state = lagrange.init(config)
  up = lagrange.update(state, losses.mmd_violation(jnp.array([0.3, 0.2]), 0.05), config)
  down = lagrange.update(state, losses.mmd_violation(jnp.array([0.01, 0.02]), 0.05), config)
  assert lagrange.value(up, config) > 1.0 > lagrange.value(down, config)
  up = lagrange.update(state, losses.cost_violation(jnp.array([25.0, 30.0]), 20.0), config)
  down = lagrange.update(state, losses.cost_violation(jnp.array([5.0, 10.0]), 20.0), config)
  assert lagrange.value(up, config) > 1.0 > lagrange.value(down, config)


def test_bad_config_and_missing_threshold_are_one_line_errors():
  with pytest.raises(bear_lag.BEARLagConfigError, match='unknown kernel'):
    bear_lag.BEARLagConfig(kernel='cosine')
  builder = bear_lag.BEARLagBuilder(bear_lag.BEARLagConfig(hidden=(8,), cvae_hidden=(8,)), 2, 2)
  with pytest.raises(bear_lag.BEARLagConfigError, match='cost_threshold is None'):
    builder.make_learner(iter([]), jax.random.PRNGKey(0))


def _config():
  return bear_lag.BEARLagConfig(
      hidden=(32, 32), cvae_hidden=(32, 32), batch_size=128, updates_per_call=UPDATES,
      actor_learning_rate=3e-3, critic_learning_rate=3e-3, cvae_learning_rate=3e-3,
      warmup_steps=200, mmd_threshold=0.1, cost_threshold=0.27,
      alpha=lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=1e-2,
                                    min_log=-5.0, max_log=10.0),
      lagrange=lagrange.LagrangeConfig(kind='pid', init=0.0, pid=(1.0, 0.1, 0.0)))


@pytest.mark.slow
def test_bear_lag_learns_the_tiny_cmdp_safely_and_round_trips(tmp_path):
  config = _config()
  builder = bear_lag.BEARLagBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  data = tiny_cmdp.make_dataset(num=20_000, seed=0)
  source = tiny_cmdp.make_iterator(data, builder.iterator_batch_size, seed=0)
  batches = [next(source) for _ in range(CALLS + 1)]
  # The last batch twice: once before and once after restoring the checkpoint.
  learner = builder.make_learner(iter(batches + batches[-1:]), jax.random.PRNGKey(0))
  for _ in range(CALLS):
    metrics = learner.step()
  assert int(learner.state.steps) == CALLS * UPDATES
  assert all(np.isfinite(float(v)) for v in metrics.values())
  assert float(metrics['lagrange_multiplier']) > 1.0  # The cost constraint was active.

  policy = jax.jit(builder.make_evaluation_policy())
  (params,) = learner.get_variables(['policy'])
  score = tiny_cmdp.score_policy(lambda obs: policy(params, jax.random.PRNGKey(1), obs))
  assert score['safe'] == 1.0, score
  assert score['mean_cost'] > 0.2, score         # Not the most conservative action...
  assert score['mean_reward'] > 0.45, score      # ...which earns at most 0.325.
  assert score['off_support'] <= 0.05, score     # The rare +2 actions did not lure it away.

  # Checkpoint round trip through the pickling checkpointer.
  ckpt = checkpointing.Checkpointer(str(tmp_path))
  ckpt.save(CALLS * UPDATES, learner.save())
  _, saved, _ = ckpt.restore_latest()
  before = jax.tree_util.tree_map(np.array, params)
  first = learner.step()
  after = jax.tree_util.tree_map(np.array, params)  # Handed-out variables survive the update.
  assert jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, before, after))
  learner.restore(saved)
  assert int(learner.state.steps) == CALLS * UPDATES
  second = learner.step()
  for name in first:
    np.testing.assert_allclose(first[name], second[name], rtol=1e-5, err_msg=name)
