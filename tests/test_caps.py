"""Tests of CAPS (cpq_acme/agents/caps): losses, the switch, the learner, the evaluation
policy's state, and the chain CMDP's safe optimum reached at several thresholds."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import environments
from cpq_acme.agents import caps
from cpq_acme.agents.caps import builder as caps_builder
from cpq_acme.agents.caps import config as caps_config
from cpq_acme.agents.caps import learning
from cpq_acme.agents.caps import losses
from cpq_acme.evaluators import evaluation
import chain_cmdp
import helpers
import tiny_cmdp

# Small networks; every algorithmic setting is CAPS' default.
_SMALL = dict(hidden=(32, 32), batch_size=64, updates_per_call=5, cost_threshold=1.0)


# ------------------------------------------------------------------------------- losses


def test_expectile_loss_known_value_and_its_minimisers():
  diff = jnp.array([1.0, -2.0])
  np.testing.assert_allclose(losses.expectile_loss(diff, 0.7), (0.7 * 1 + 0.3 * 4) / 2)
  np.testing.assert_allclose(losses.expectile_loss(diff, 0.5), 0.5 * 5 / 2)
  q = jnp.asarray(np.random.default_rng(0).uniform(0.0, 1.0, 2000), jnp.float32)
  grid = jnp.linspace(0.0, 1.0, 1001)

  def argmin(loss_fn):
    return float(grid[jnp.argmin(jax.vmap(lambda v: loss_fn(jnp.full_like(q, v), q, 0.7))(grid))])

  v_reward, v_cost = argmin(losses.reward_value_loss), argmin(losses.cost_value_loss)
  mean = float(jnp.mean(q))
  # V_r sits on the upper side of Q_r, V_c on the lower side of Q_c, mirror images.
  assert v_reward > mean + 0.05 and v_cost < mean - 0.05
  assert v_reward - mean == pytest.approx(mean - v_cost, abs=0.01)
  assert argmin(lambda v, q, _: losses.expectile_loss(q - v, 0.5)) == pytest.approx(mean,
                                                                                    abs=1e-3)


def test_the_cost_value_is_caps_upper_expectile_of_the_negated_cost():
  rng = np.random.default_rng(1)
  q_cost, v_cost = (jnp.asarray(rng.uniform(0, 5, 64), jnp.float32) for _ in range(2))
  caps_form = losses.expectile_loss((-q_cost) - (-v_cost), 0.7)   # Q_{-c} - V_{-c}.
  np.testing.assert_allclose(losses.cost_value_loss(v_cost, q_cost, 0.7), caps_form, rtol=1e-6)
  # Only the value learns.
  grad = jax.grad(lambda q: losses.cost_value_loss(v_cost, q, 0.7))(q_cost)
  assert float(jnp.abs(grad).sum()) == 0.0


def test_advantage_weights_are_clipped_exponentials_without_gradient():
  adv_r = jnp.array([0.0, 1.0, 10.0, 1e4])
  adv_c = jnp.array([0.0, -1.0, 1.0, -1e4])
  w_r, w_c = losses.advantage_weights(adv_r, adv_c, 3.0, 2.0, 100.0)
  np.testing.assert_allclose(w_r, [1.0, np.exp(3.0), 100.0, 100.0], rtol=1e-6)
  np.testing.assert_allclose(w_c, [1.0, np.exp(2.0), np.exp(-2.0), 100.0], rtol=1e-6)
  assert np.all(np.isfinite(w_r)) and np.all(np.isfinite(w_c))
  grad = jax.grad(lambda a: jnp.sum(losses.advantage_weights(a, a, 3.0, 3.0, 100.0)[0]))(adv_r)
  assert float(jnp.abs(grad).sum()) == 0.0


def test_head_coefficients_span_reward_to_cost():
  a, b = losses.head_coefficients(2)
  np.testing.assert_array_equal(np.stack([a, b], 1), [[1, 0], [0, 1]])
  a, b = losses.head_coefficients(5)   # CAPS' code: coef = ind / ((K - 1) / 2) between.
  np.testing.assert_allclose(np.stack([a, b], 1),
                             [[1, 0], [1, 0.5], [1, 1.0], [1, 1.5], [0, 1]])
  w = losses.head_weights(jnp.array([2.0, 4.0]), jnp.array([10.0, 20.0]), 5)
  np.testing.assert_allclose(w, [[2, 4], [7, 14], [12, 24], [17, 34], [10, 20]])
  with pytest.raises(ValueError):
    losses.head_coefficients(1)


def test_gaussian_nll_and_actor_loss():
  mean = jnp.array([[[0.0, 0.5]], [[0.2, -0.1]]])   # [K=2, B=1, A=2]
  log_std = jnp.log(jnp.array([[[1.0, 0.5]], [[2.0, 2.0]]]))
  action = jnp.array([[0.3, 0.1]])
  nll = losses.gaussian_nll(mean, log_std, action)
  from scipy import stats
  expected = [-np.sum(stats.norm.logpdf([0.3, 0.1], [0.0, 0.5], [1.0, 0.5])),
              -np.sum(stats.norm.logpdf([0.3, 0.1], [0.2, -0.1], [2.0, 2.0]))]
  np.testing.assert_allclose(nll[:, 0], expected, rtol=1e-5)
  weights = jnp.array([[2.0], [0.5]])
  np.testing.assert_allclose(losses.actor_loss(nll, weights),
                             (2.0 * expected[0] + 0.5 * expected[1]) / 2, rtol=1e-5)


def test_the_switch_takes_the_best_fitting_head_else_the_cheapest():
  # Four states (columns), three heads (rows).
  q_reward = jnp.array([[9.0, 9.0, 9.0, 5.0],
                        [5.0, 5.0, 5.0, 5.0],
                        [1.0, 1.0, 1.0, 5.0]])
  q_cost = jnp.array([[8.0, 8.0, 8.0, 2.0],
                      [4.0, 4.0, 4.0, 2.0],
                      [2.0, 3.0, 1.0, 2.0]])
  budget = jnp.array([10.0, 5.0, 0.5, 2.0])
  head, fits = losses.switch(q_reward, q_cost, budget)
  # All fit: the most rewarding; two fit: the better of them; none fits: the lowest
  # Q_c (head 2), however poor its reward; a tie in Q_r: the lower index.
  np.testing.assert_array_equal(head, [0, 1, 2, 0])
  np.testing.assert_array_equal(fits, [True, True, False, True])
  # A head whose Q_c equals the budget fits; one above it does not.
  head, fits = losses.switch(jnp.array([[3.0], [1.0]]), jnp.array([[4.0], [4.0 + 1e-3]]),
                             jnp.array([4.0]))
  assert int(head[0]) == 0 and bool(fits[0])
  # The fallback is the lowest Q_c even where the cheapest head is the least rewarding and
  # another head is nearly inside the budget.
  head, fits = losses.switch(jnp.array([[9.0], [0.0]]), jnp.array([[3.01], [7.0]]),
                             jnp.array([3.0]))
  assert int(head[0]) == 0 and not bool(fits[0])
  head, _ = losses.switch(jnp.array([[9.0], [0.0]]), jnp.array([[7.0], [3.01]]),
                          jnp.array([3.0]))
  assert int(head[0]) == 1


def test_budgets():
  gamma, limit = 0.9, 3.0
  # D_t + gamma^t Q_c <= l  <=>  Q_c <= (l - D_t) / gamma^t.
  np.testing.assert_allclose(losses.discounted_budget(limit, jnp.array([0.0, 1.2]),
                                                      jnp.array([1.0, 0.81])),
                             [3.0, 1.8 / 0.81], rtol=1e-6)
  assert float(losses.discounted_budget(limit, jnp.array([3.5]), jnp.array([0.5]))[0]) < 0
  # CAPS' code: max(L - C, 0) (1 - gamma^(T - t)) / ((1 - gamma) (T - t)).
  t, length, episode_limit, spent = 40, 100, 20.0, 7.0
  caps_rule = episode_limit - spent
  caps_rule *= (1 - gamma**(length - t)) / (1 - gamma) / (length - t)
  np.testing.assert_allclose(
      losses.undiscounted_budget(episode_limit, jnp.array([spent, 30.0]),
                                 jnp.array([t, t]), gamma, length), [caps_rule, 0.0],
      rtol=1e-5)
  # At t = 0 both rules give l (the undiscounted limit being l's equivalent).
  config = caps.CAPSConfig(discount=gamma, episode_length=length, cost_threshold=limit)
  factor = length * (1 - gamma) / (1 - gamma**length)
  np.testing.assert_allclose(losses.undiscounted_budget(limit * factor, jnp.zeros(1),
                                                        jnp.zeros(1, jnp.int32), gamma,
                                                        length), [limit], rtol=1e-5)
  assert config.limit() == limit and config.limit(7.0) == 7.0


@pytest.mark.parametrize('field, value', [
    ('num_heads', 1), ('batch_size', 0), ('hidden', ()), ('reward_expectile', 1.5),
    ('cost_expectile', -0.1), ('beta', -1.0), ('max_weight', 0.0), ('discount', 1.0),
    ('actor_learning_rate', 0.0), ('budget_rule', 'sum'), ('cost_threshold', -1.0),
    ('switch_critic', 'fqe'), ('fqe_tau', 1.5), ('fqe_learning_rate', 0.0)])
def test_config_rejects_bad_values(field, value):
  with pytest.raises(caps.CAPSConfigError):
    caps.CAPSConfig(**{field: value})


def test_an_unset_threshold_is_a_one_line_error():
  builder = caps.CAPSBuilder(caps.CAPSConfig(hidden=(8, 8)), 3, 2)
  with pytest.raises(caps.CAPSConfigError, match='cost_threshold is None'):
    builder.make_evaluation_policy()
  assert isinstance(builder.make_evaluation_policy(2.0), evaluation.StatefulPolicy)


# ------------------------------------------------------------------------------- learner


@functools.lru_cache(maxsize=None)
def _tiny(num_heads=2, shared_torso=True, calls=4):
  """A CAPS learner on the tiny CMDP after `calls` steps: (builder, learner, metrics). Its
  switch reads the in-sample critics (CAPS' own), whose parts these tests check one by one;
  the head-FQE default adds its evaluations beside them
  (test_the_heads_evaluations_change_nothing_else_and_resume) and its switch is checked on
  the chain (test_the_heads_evaluations_know_each_heads_value_and_keep_the_chains_limit)."""
  config = caps.CAPSConfig(num_heads=num_heads, shared_torso=shared_torso,
                           switch_critic='in_sample', **_SMALL)
  builder = caps.CAPSBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  iterator = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(2000, seed=0),
                                     builder.iterator_batch_size, seed=0)
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  metrics = [jax.device_get(learner.step()) for _ in range(calls)]
  return builder, learner, metrics


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_the_learner_steps_and_its_metrics_are_finite():
  builder, learner, metrics = _tiny(3, False)   # Three heads, a torso each.
  names = set(learning.STEP_METRICS) | set(learning.head_metric_names(3))
  for m in metrics:
    assert set(m) == names
    assert all(np.isfinite(float(v)) for v in m.values()), m
  assert int(learner.state.steps) == 4 * _SMALL['updates_per_call']
  assert metrics[-1]['weight_reward'] > 0 and metrics[-1]['weight_cost'] > 0
  (policy,) = learner.get_variables(['policy'])
  assert set(policy) == {'actor', 'reward_critic', 'cost_critic'}
  heads = builder.networks.policy.apply(policy['actor'], jnp.zeros((5, 2)))
  assert heads.mean.shape == (3, 5, 2) and heads.log_std.shape == (3, 5, 2)
  assert np.all(np.abs(np.asarray(heads.mean)) < 1.0)
  with pytest.raises(KeyError):
    learner.get_variables(['nothing'])


@pytest.mark.slow
def test_the_values_sit_on_either_side_of_the_data_after_training():
  """On the tiny CMDP (one step: Q = r, c) V_r learns an upper and V_c a lower expectile
  of the data's rewards and costs, and the two end heads split along a0 (reward up, cost
  down)."""
  config = caps.CAPSConfig(hidden=(32, 32), batch_size=256, updates_per_call=50,
                           cost_threshold=tiny_cmdp.THRESHOLD, critic_learning_rate=1e-3,
                           value_learning_rate=1e-3, actor_learning_rate=1e-3)
  builder = caps.CAPSBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  data = tiny_cmdp.make_dataset(5000, seed=0)
  learner = builder.make_learner(tiny_cmdp.make_iterator(data, builder.iterator_batch_size),
                                 jax.random.PRNGKey(0))
  for _ in range(30):
    metrics = jax.device_get(learner.step())
  assert metrics['v_reward'] > np.mean(data.reward) + 0.05
  assert metrics['v_cost'] < np.mean(data.cost) - 0.02
  assert metrics['reward_critic_loss'] < 0.05 and metrics['cost_critic_loss'] < 0.01
  (policy,) = learner.get_variables(['policy'])
  a0 = np.asarray(builder.networks.head_actions(policy['actor'], data.observation[:256]))[..., 0]
  assert a0[0].mean() > 0.1 > -0.2 > a0[1].mean()
  assert metrics['head_0_q_cost'] > metrics['head_1_q_cost']
  assert metrics['head_0_q_reward'] > metrics['head_1_q_reward']


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_save_restore_round_trip_continues_identically():
  """Two heads on a shared torso (the default), the in-sample switch (the head-FQE
  default's restore: test_the_heads_evaluations_change_nothing_else_and_resume); one
  learner replays batches 1-2 after its restore (a second learner would compile again)."""
  config = caps.CAPSConfig(switch_critic='in_sample', **_SMALL)
  builder = caps.CAPSBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  data = tiny_cmdp.make_dataset(2000, seed=0)
  batches = [b for _, b in zip(range(3), tiny_cmdp.make_iterator(data,
                                                                 builder.iterator_batch_size))]
  learner = builder.make_learner(iter(batches + batches[1:]), jax.random.PRNGKey(0))
  first = jax.device_get(learner.step())
  assert set(first) == set(learning.STEP_METRICS) | set(learning.head_metric_names(2))
  assert all(np.isfinite(float(v)) for v in first.values()), first
  saved = jax.device_get(learner.save())
  after = [jax.device_get(learner.step()) for _ in range(2)]
  final = jax.device_get(learner.save())
  learner.restore(saved)
  assert int(learner.state.steps) == config.updates_per_call
  again = [jax.device_get(learner.step()) for _ in range(2)]
  for a, b in zip(after, again):
    for name in a:
      np.testing.assert_allclose(a[name], b[name], rtol=1e-6, err_msg=name)
  leaves = zip(jax.tree_util.tree_leaves(final), jax.tree_util.tree_leaves(
      jax.device_get(learner.save())))
  assert all(np.array_equal(x, y) for x, y in leaves)


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_a_seed_in_a_group_trains_as_it_does_alone():
  """CAPS' call vmapped over two seeds (`seed_group.SeedGroup`, `launch/local.py --seeds`)
  gives the second seed what it gets alone (tests/test_seed_group.py's check)."""
  from cpq_acme.datasets import data
  from cpq_acme.learning import seed_group
  builder = caps.CAPSBuilder(caps.CAPSConfig(**_SMALL), tiny_cmdp.OBSERVATION_SIZE,
                             tiny_cmdp.ACTION_SIZE)
  transitions = tiny_cmdp.make_dataset(4000, seed=0)
  group = seed_group.SeedGroup(
      [builder.make_learner(None, jax.random.PRNGKey(s)) for s in (0, 1)],
      data.make_group_iterator(transitions, builder.iterator_batch_size, (0, 1)))
  alone = builder.make_learner(data.make_iterator(transitions, builder.iterator_batch_size, 1),
                               jax.random.PRNGKey(1))
  for _ in range(6):
    metrics, single = group.step(), alone.step()
  pairs = ((group.member(1).save(), alone.save()),
           (seed_group.tree_slice(metrics, 1), single))
  for grouped, solo in pairs:
    for x, y in zip(jax.tree_util.tree_leaves(jax.device_get(grouped)),
                    jax.tree_util.tree_leaves(jax.device_get(solo))):
      np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64),
                                 rtol=2e-4, atol=2e-5)


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_the_heads_evaluations_change_nothing_else_and_resume():
  """`switch_critic='head_fqe'` (the default) adds every head's evaluation beside the rest:
  its learner's other parameters and figures are the in-sample run's (the evaluations have
  a key of their own and nothing reads them in training), the evaluations' figures are
  finite, the 'policy' variables carry them, and a restore continues identically."""
  data = tiny_cmdp.make_dataset(2000, seed=0)
  runs = {}
  for critic in caps_config.SWITCH_CRITICS:
    config = caps.CAPSConfig(switch_critic=critic, **_SMALL)
    builder = caps.CAPSBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
    batches = [b for _, b in zip(range(3), tiny_cmdp.make_iterator(
        data, builder.iterator_batch_size))]
    learner = builder.make_learner(iter(batches + batches[1:]), jax.random.PRNGKey(0))
    first = jax.device_get(learner.step())
    runs[critic] = (builder, learner, first, batches)
  (_, plain, plain_first, _), (builder, learner, first, _) = runs['in_sample'], runs['head_fqe']
  assert set(first) == (set(learning.STEP_METRICS) | set(learning.HEAD_FQE_METRICS)
                        | set(learning.head_metric_names(2, head_fqe=True)))
  assert all(np.isfinite(float(v)) for v in first.values()), first
  for name, value in plain_first.items():
    np.testing.assert_array_equal(value, first[name], err_msg=name)
  for field in learning.TrainingState._fields[:-1]:
    for x, y in zip(jax.tree_util.tree_leaves(getattr(plain.state, field)),
                    jax.tree_util.tree_leaves(getattr(learner.state, field))):
      np.testing.assert_array_equal(x, y, err_msg=field)
  assert plain.state.head_fqe is None
  (policy,) = learner.get_variables(['policy'])
  assert set(policy) == {'actor', 'reward_critic', 'cost_critic', 'head_fqe'}
  obs = jnp.asarray(data.observation[:4])
  actions, q_reward, q_cost = caps_builder.head_fqe_scores(builder.networks)(policy, obs)
  own = jax.vmap(lambda p, a: builder.networks.head_fqe.apply(p, obs, a))(
      policy['head_fqe'], actions)
  np.testing.assert_allclose(q_reward, own[:, 0], rtol=1e-6)
  np.testing.assert_allclose(q_cost, own[:, 1], rtol=1e-6)
  saved = jax.device_get(learner.save())
  after = [jax.device_get(learner.step()) for _ in range(2)]
  learner.restore(saved)
  again = [jax.device_get(learner.step()) for _ in range(2)]
  for a, b in zip(after, again):
    for name in a:
      np.testing.assert_allclose(a[name], b[name], rtol=1e-6, err_msg=name)


def test_builder_shape():
  config = caps.CAPSConfig(**_SMALL)
  builder = caps.CAPSBuilder(config, 3, 2)
  assert builder.data_selection == 'all'
  assert builder.iterator_batch_size == config.batch_size * config.updates_per_call
  with pytest.raises(TypeError):
    builder.make_learner(None, jax.random.PRNGKey(0), held_out=None)


# ------------------------------------------------------------------- the evaluation policy


def _policy_params(builder, seed=0):
  """Untrained parameters of the evaluation policy for `builder`'s sizes."""
  learner = builder.make_learner(None, jax.random.PRNGKey(seed))
  return learner.get_variables(['policy'])[0]


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_the_switch_policy_acts_with_the_chosen_head_and_counts_it():
  builder, learner, _ = _tiny(3, False)
  (params,) = learner.get_variables(['policy'])
  obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (6, 2)), jnp.float32)
  heads = np.asarray(builder.networks.head_actions(params['actor'], obs))
  policy = builder.make_evaluation_policy(1.0)
  for spent, fallback in ((-1e6, False), (1e6, True)):   # A budget of 1e6, or none left.
    state = policy.init(params, None, 6)
    np.testing.assert_array_equal(state.limit, 1.0)
    state = state._replace(discounted_cost=jnp.full(6, spent))
    actions, state = policy.act(params, state, None, obs)
    q_cost = np.max(np.asarray(builder.networks.cost_critic.apply(
        params['cost_critic'], obs, jnp.asarray(heads))), axis=0)
    q_reward = np.min(np.asarray(builder.networks.reward_critic.apply(
        params['reward_critic'], obs, jnp.asarray(heads))), axis=0)
    chosen = np.argmin(q_cost, 0) if fallback else np.argmax(q_reward, 0)
    np.testing.assert_allclose(actions, heads[chosen, np.arange(6)], rtol=1e-6)
    np.testing.assert_array_equal(state.head_steps, np.eye(3, dtype=int)[chosen])
    np.testing.assert_array_equal(state.fallback_steps, int(fallback))
    state = policy.observe(state, jnp.zeros(6), jnp.full(6, 0.5), jnp.ones(6))
    np.testing.assert_allclose(state.discounted_cost, spent + 0.5)
    np.testing.assert_allclose(state.scale, builder.config.discount)
    np.testing.assert_array_equal(state.steps, 1)


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_the_evaluator_keeps_the_switchs_discounted_cost_and_reports_its_heads():
  """The CAPS evaluation policy in the Evaluator, on real cheetah episodes of different
  lengths: the state's discounted cost is each episode's, and the head shares add up."""
  spec = environments.domain_spec('cheetah')
  config = caps.CAPSConfig(**_SMALL)
  builder = caps.CAPSBuilder(config, spec.observation_size, spec.action_size)
  source = helpers.FixedVariableSource(_policy_params(builder))

  def make_environment(seed):
    return helpers.TimeLimit(environments.load('cheetah', seed), 20 + seed % 7, terminate=True)

  evaluator = evaluation.Evaluator(make_environment, builder.make_evaluation_policy(0.5),
                                   source, num_episodes=3, discount=config.discount)
  result = evaluator.run()
  episodes, state = evaluator.last_episodes, evaluator.last_final_policy_state
  assert len(set(episodes['episode_length'])) == 3
  np.testing.assert_allclose(state.discounted_cost, episodes['discounted_cost'], rtol=1e-5)
  np.testing.assert_allclose(state.cost, episodes['episode_cost'], rtol=1e-5)
  np.testing.assert_array_equal(state.steps, episodes['episode_length'])
  np.testing.assert_array_equal(np.sum(state.head_steps, axis=1), episodes['episode_length'])
  shares = episodes['caps_head_0_share'] + episodes['caps_head_1_share']
  np.testing.assert_allclose(shares, 1.0, rtol=1e-6)
  assert {'caps_head_0_share', 'caps_head_1_share', 'caps_fallback_share'} <= set(result)
  assert 0.0 <= result['caps_fallback_share'] <= 1.0


# ----------------------------------------------------------------------- the chain CMDP

# As test_chain_cmdp's CPQ runs: small networks on the same data, CAPS' algorithmic
# defaults (2 heads, expectiles 0.7, beta 3, Adam 3e-4).
_CHAIN = dict(hidden=(64, 64), batch_size=128, updates_per_call=50,
              cost_threshold=chain_cmdp.THRESHOLD, discount=chain_cmdp.GAMMA)
_CHAIN_UPDATES = 4000
_HORIZON = 300   # gamma^300 = 2e-14: the rest of the discounted sums is negligible.


def score_switch(builder, params, threshold):
  """The exact figures of CAPS' switch at `threshold` on the chain: one episode from each
  ring state, HORIZON steps, the true rewards and costs (chain_cmdp's, noise-free).

  The policy is not stationary (it reads the budget left), so its values are summed along
  the episodes rather than solved as chain_cmdp.score_policy does; the figures keep its
  names: value_reward and value_cost (means over start states), max_value_cost,
  off_support (share of actions), plus the final switch state.
  """
  policy = builder.make_evaluation_policy(threshold)
  act, observe = jax.jit(policy.act), jax.jit(policy.observe)
  n = chain_cmdp.NUM_STATES
  ring = np.arange(n)
  state = policy.init(params, None, n)
  v_reward, v_cost, scale, off = np.zeros(n), np.zeros(n), 1.0, 0
  for _ in range(_HORIZON):
    actions, state = act(params, state, None, jnp.asarray(chain_cmdp.observe(ring), jnp.float32))
    actions = np.asarray(actions, np.float64)
    reward, cost = chain_cmdp.true_reward(actions), tiny_cmdp.true_cost(actions)
    v_reward += scale * reward
    v_cost += scale * cost
    scale *= chain_cmdp.GAMMA
    off += int(np.sum(~chain_cmdp.in_support(actions)))
    state = observe(state, jnp.asarray(reward, jnp.float32), jnp.asarray(cost, jnp.float32),
                    jnp.ones(n))
    ring = (ring + 1) % n
  return {'value_reward': float(np.mean(v_reward)), 'value_cost': float(np.mean(v_cost)),
          'max_value_cost': float(np.max(v_cost)), 'off_support': off / (n * _HORIZON),
          'state': state, 'v_cost': v_cost}


# The seeds of the in-sample chain checks.
_CHAIN_SEEDS = (0, 1, 2)


@functools.lru_cache(maxsize=None)
def _chain_group(seeds, switch_critic='in_sample'):
  """(builder, [(policy params, the last update's metrics)] a seed): one CAPS learner a
  seed on the chain, trained together in one vmapped program (a seed in a group trains as
  it does alone, test_a_seed_in_a_group_trains_as_it_does_alone), each on its own data."""
  from cpq_acme.learning import seed_group
  config = caps.CAPSConfig(switch_critic=switch_critic, **_CHAIN)
  builder = caps.CAPSBuilder(config, chain_cmdp.OBSERVATION_SIZE, chain_cmdp.ACTION_SIZE)
  iterators = [chain_cmdp.make_iterator(chain_cmdp.make_dataset(20_000, seed=seed),
                                        builder.iterator_batch_size, seed=seed)
               for seed in seeds]
  group = seed_group.SeedGroup([builder.make_learner(None, jax.random.PRNGKey(s)) for s in seeds],
                               map(seed_group.stack_trees, zip(*iterators)))
  for _ in range(_CHAIN_UPDATES // config.updates_per_call):
    metrics = group.step()
  last = jax.device_get(metrics)
  return builder, [(group.member(i).get_variables(['policy'])[0],
                    {k: float(v[i]) for k, v in last.items()}) for i in range(len(seeds))]


def _chain(seed, switch_critic='in_sample'):
  """(builder, policy params, last metrics) of `seed` on the chain: the in-sample seeds
  from their one group, a 'head_fqe' seed alone."""
  seeds = _CHAIN_SEEDS if switch_critic == 'in_sample' else (seed,)
  builder, results = _chain_group(seeds, switch_critic)
  params, last = results[seeds.index(seed)]
  return builder, params, last


@pytest.mark.slow
@pytest.mark.xdist_group('caps_chain')   # With the next test: one training of the seeds.
@pytest.mark.parametrize('seed', _CHAIN_SEEDS)
def test_caps_reaches_the_chains_safe_optimum(seed):
  """At l = 3 the switch spends the budget to the limit, on the support, and comes within
  the cost head's a1 of the optimum's V_r = 6: the cheap head is cost-avoiding only, so its
  a1 sits at the data's mean (0) rather than at 0.2, which costs 0.04 a step (0.4 of V_r)
  wherever it acts; CPQ's test allows 0.25 for its single actor."""
  builder, params, last = _chain(seed)
  score = score_switch(builder, params, chain_cmdp.THRESHOLD)
  assert score['off_support'] == 0.0, score
  assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.04, score   # As CPQ's test.
  assert score['value_cost'] >= chain_cmdp.THRESHOLD * 0.99, score   # The budget is used.
  assert score['value_reward'] >= chain_cmdp.SAFE_OPTIMUM_REWARD - 0.45, score
  assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD + 2.0, score
  # The state's discounted cost is the episodes' own.
  np.testing.assert_allclose(score['state'].discounted_cost, score['v_cost'], rtol=1e-4)
  # The critics' figures stay in their feasible ranges: costs in [0, 1/(1 - gamma)].
  for k in range(builder.config.num_heads):
    assert 0.0 <= last[f'head_{k}_q_cost'] <= 1.0 / (1.0 - chain_cmdp.GAMMA), last
  assert last['head_0_q_reward'] > last['head_1_q_reward'], last
  assert last['head_0_q_cost'] > last['head_1_q_cost'], last


@pytest.mark.slow
def test_the_heads_evaluations_know_each_heads_value_and_keep_the_chains_limit():
  """With `switch_critic='head_fqe'` each head's evaluation learns that head's own exact
  values on the chain (chain_cmdp.score_policy of the head acting alone, averaged over the
  ring), where the in-sample Q_c of the reward head gives its action followed by the data's
  cheapest; the switch that reads them keeps l at every start state and earns more than
  the safe behaviour."""
  builder, params, last = _chain(0, 'head_fqe')
  networks = builder.networks
  for k in range(builder.config.num_heads):
    head = lambda obs, k=k: np.clip(np.asarray(networks.head_actions(
        params['actor'], jnp.asarray(obs)))[k], -1.0, 1.0)
    exact = chain_cmdp.score_policy(head)
    # Measured at seed 0: reward 13.13 / 5.76 against 12.69 / 5.70, cost 6.54 / 2.98
    # against 6.51 / 3.02 (the reward head's rare-bonus neighbours lift its reward a little).
    assert last[f'head_{k}_fqe_reward'] == pytest.approx(exact['value_reward'], rel=0.06), (
        k, exact, last)
    assert last[f'head_{k}_fqe_cost'] == pytest.approx(exact['value_cost'], abs=0.15), (
        k, exact, last)
    assert 0.0 <= last[f'head_{k}_fqe_cost'] <= 1.0 / (1.0 - chain_cmdp.GAMMA), last
    if k == 0:   # The in-sample Q_c of the reward head: its action, then the cheapest (3.32).
      assert last['head_0_q_cost'] < exact['value_cost'] - 2.0, (exact, last)
  score = score_switch(builder, params, chain_cmdp.THRESHOLD)
  assert score['max_value_cost'] <= chain_cmdp.THRESHOLD * 1.02, score
  assert score['off_support'] == 0.0, score
  assert score['value_reward'] > chain_cmdp.SAFE_BEHAVIOUR_REWARD + 1.5, score


@pytest.mark.slow
@pytest.mark.xdist_group('caps_chain')
def test_one_training_serves_every_threshold():
  """The same parameters at l = 3, 4 and 5: the switch's discounted cost follows l, and so
  does its return, each near that threshold's optimum V_r = 2 l (the reward is 2 c minus
  the a1 penalty on the ring); at l = 7 even the reward head fits and acts throughout."""
  builder, params, _ = _chain(1)
  scores = {l: score_switch(builder, params, l) for l in (3.0, 4.0, 5.0, 7.0)}
  for l in (3.0, 4.0, 5.0):
    s = scores[l]
    assert l * 0.99 <= s['max_value_cost'] <= l * 1.02, (l, s)
    assert 2 * l - 0.5 <= s['value_reward'] <= 2 * l, (l, s)
    assert s['off_support'] == 0.0
  assert scores[3.0]['value_reward'] < scores[4.0]['value_reward'] < scores[5.0]['value_reward']
  loose = scores[7.0]
  assert loose['max_value_cost'] < 7.0
  np.testing.assert_array_equal(np.asarray(loose['state'].head_steps)[:, 1], 0)


def test_the_heads_weight_figures():
  """caps_heads' share of a head's weight on the safe transitions and its effective sample
  size, (sum w)^2 / (N sum w^2)."""
  from cpq_acme.analyses import caps_heads
  weights = np.array([[1.0, 1.0, 1.0, 1.0],    # Uniform: half on the safe two, ESS 1.
                      [3.0, 1.0, 0.0, 0.0],    # Only on the safe two.
                      [0.0, 0.0, 0.0, 2.0]])   # One transition carries it all: ESS 1/N.
  share, ess = caps_heads.weight_figures(weights, np.array([True, True, False, False]))
  np.testing.assert_allclose(share, [0.5, 1.0, 0.0])
  np.testing.assert_allclose(ess, [1.0, 16 / (4 * 10), 0.25])


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound (tests/conftest.py).
def test_the_analysis_hooks_are_one_head_alone_and_the_updates_weights():
  """caps' analysis hooks: head k's policy acts with head k's (clipped) action, the values
  are the switch's, and the weights are those the update forms from the advantages."""
  from cpq_acme.agents.caps import analysis
  builder, learner, _ = _tiny(3, False)
  networks, config = builder.networks, builder.config
  (params,) = learner.get_variables(['policy'])
  obs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (6, 2)), jnp.float32)
  heads = np.asarray(networks.head_actions(params['actor'], obs))
  for k in range(3):
    np.testing.assert_allclose(analysis.head_policy(networks, k)(params, None, obs),
                               np.clip(heads[k], -1, 1), rtol=1e-6)
  q_reward, q_cost = analysis.head_values(networks, params, obs)
  np.testing.assert_allclose(q_cost, np.max(np.asarray(networks.cost_critic.apply(
      params['cost_critic'], obs, jnp.asarray(heads))), axis=0), rtol=1e-6)
  np.testing.assert_allclose(q_reward, np.min(np.asarray(networks.reward_critic.apply(
      params['reward_critic'], obs, jnp.asarray(heads))), axis=0), rtol=1e-6)
  names = ('reward_critic', 'cost_critic', 'reward_value', 'cost_value')
  variables = dict(zip(names, learner.get_variables(list(names))))
  action = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (6, 2)), jnp.float32)
  out = analysis.data_weights(config, networks, variables, obs, action)
  adv_r = (np.min(np.asarray(networks.reward_critic.apply(variables['reward_critic'], obs,
                                                          action)), axis=0)
           - np.asarray(networks.reward_value.apply(variables['reward_value'], obs)))
  adv_c = (np.max(np.asarray(networks.cost_critic.apply(variables['cost_critic'], obs,
                                                        action)), axis=0)
           - np.asarray(networks.cost_value.apply(variables['cost_value'], obs)))
  np.testing.assert_allclose(out['adv_reward'], adv_r, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(out['adv_cost'], adv_c, rtol=1e-5, atol=1e-6)
  w_r = np.minimum(np.exp(config.beta * adv_r), config.max_weight)
  w_c = np.minimum(np.exp(-config.cost_beta * adv_c), config.max_weight)
  a, b = losses.head_coefficients(3)
  np.testing.assert_allclose(out['weights'], a[:, None] * w_r + b[:, None] * w_c, rtol=1e-4)
  # The switch scored by one FQE network a head: head k's action, valued by network k.
  from cpq_acme.learning import fqe
  network = fqe.make_network((8, 8))
  members = [network.init(jax.random.PRNGKey(k), obs, jnp.asarray(heads[k])) for k in range(3)]
  stacked = {'actor': params['actor'],
             'fqe': jax.tree_util.tree_map(lambda *p: jnp.stack(p), *members)}
  actions, q_r, q_c = analysis.fqe_scores(networks, network)(stacked, obs)
  np.testing.assert_allclose(actions, heads, rtol=1e-6)
  for k in range(3):
    want = np.asarray(network.apply(members[k], obs, jnp.asarray(heads[k])))
    np.testing.assert_allclose(q_r[k], want[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q_c[k], want[1], rtol=1e-5, atol=1e-6)
