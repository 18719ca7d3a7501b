"""Tests of BCQ's shared machinery (cpq_acme/learning/bcq.py) and of BCQ-Lagrangian (agents/bcq_lag)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpq_acme.learning import bcq
from cpq_acme.utils import checkpointing
from cpq_acme.learning import cvae as cvae_lib
from cpq_acme.learning import lagrange
from cpq_acme.learning import learning_utils
from cpq_acme.agents import bcq_lag
from cpq_acme.agents import registry
from cpq_acme.agents.bcq_lag import learning
from cpq_acme.agents.bcq_lag import losses
import tiny_cmdp

# --- cpq_acme/learning/bcq.py ---------------------------------------------------------------------


def test_perturbation_is_bounded_by_phi_and_stays_in_the_action_box():
  phi = 0.05
  net = bcq.perturbation_network(3, hidden=(16,), phi=phi)
  obs = jax.random.normal(jax.random.PRNGKey(0), (64, 4))
  actions = jax.random.uniform(jax.random.PRNGKey(1), (5, 64, 3), minval=-1.0, maxval=1.0)
  actions = actions.at[0].set(jnp.sign(actions[0]))  # Some candidates on the box's faces.
  params = jax.jit(net.init)(jax.random.PRNGKey(2), obs, actions[0])
  # Huge weights saturate the tanh: the move reaches phi but never exceeds it.
  big = jax.tree_util.tree_map(lambda w: 1e3 * w + 1.0, params)
  apply = jax.jit(net.apply)
  for p in (params, big):
    out = apply(p, obs, actions)
    assert out.shape == actions.shape
    assert float(jnp.max(jnp.abs(out - actions))) <= phi + 1e-6
    assert float(jnp.max(jnp.abs(out))) <= 1.0
  assert float(jnp.max(jnp.abs(apply(big, obs, actions)[1:] - actions[1:]))) > 0.9 * phi
  # The untrained network barely moves the actions (its head starts near zero).
  assert float(jnp.max(jnp.abs(apply(params, obs, actions) - actions))) < 0.2 * phi


def test_perturbation_broadcasts_states_over_candidates():
  net = bcq.perturbation_network(2, hidden=(8, 8))
  obs = jax.random.normal(jax.random.PRNGKey(0), (6, 3))
  actions = jax.random.uniform(jax.random.PRNGKey(1), (4, 6, 2), minval=-1, maxval=1)
  params = jax.jit(net.init)(jax.random.PRNGKey(2), obs, actions[0])
  big = jax.tree_util.tree_map(lambda w: 30.0 * w, params)
  apply = jax.jit(net.apply)
  batched = apply(big, obs, actions)
  for j in range(4):
    np.testing.assert_allclose(batched[j], apply(big, obs, actions[j]), rtol=1e-5, atol=1e-6)
  with pytest.raises(bcq.BCQError):
    net.apply(params, obs, jnp.zeros((6, 3)))
  with pytest.raises(bcq.BCQError):
    bcq.perturbation_network(2, hidden=(8,), phi=-0.1)


def test_soft_clipped_double_q_mixes():
  q = jnp.array([[1.0, 5.0], [3.0, 2.0]])  # [2 critics, 2 states]
  np.testing.assert_allclose(bcq.soft_clipped_min(q, 0.75),
                             [0.75 * 1 + 0.25 * 3, 0.75 * 2 + 0.25 * 5])
  np.testing.assert_allclose(bcq.soft_clipped_max(q, 0.75),
                             [0.75 * 3 + 0.25 * 1, 0.75 * 5 + 0.25 * 2])
  np.testing.assert_allclose(bcq.soft_clipped_min(q, 1.0), jnp.min(q, axis=0))


def test_candidate_selection_helpers():
  q_r = jnp.array([[1.0, 4.0, 0.0], [3.0, 2.0, 1.0], [2.0, 9.0, 2.0]])  # [n=3, B=3]
  q_c = jnp.array([[0.1, 0.1, 5.0], [0.9, 0.1, 4.0], [0.2, 0.9, 6.0]])
  np.testing.assert_array_equal(bcq.argmax_index(q_r), [1, 2, 2])
  # State 0: candidate 1 is best but over the limit 0.5; state 1: candidate 2 likewise;
  # state 2: nothing is safe, so the lowest cost (candidate 1).
  np.testing.assert_array_equal(bcq.safe_argmax_index(q_r, q_c, 0.5), [2, 0, 1])
  index = jnp.array([2, 0, 1])
  np.testing.assert_allclose(bcq.take(q_r, index), [2.0, 4.0, 1.0])
  np.testing.assert_allclose(bcq.take(jnp.stack([q_r, -q_r]), index), [[2, 4, 1], [-2, -4, -1]])
  candidates = jnp.arange(3 * 3 * 2, dtype=jnp.float32).reshape(3, 3, 2)
  np.testing.assert_allclose(bcq.take_actions(candidates, index),
                             [candidates[2, 0], candidates[0, 1], candidates[1, 2]])


def test_make_policy_acts_with_the_chosen_perturbed_cvae_sample():
  cvae = cvae_lib.make_cvae(2, hidden=(8,))
  net = bcq.perturbation_network(2, hidden=(8,))
  obs = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
  weights = jnp.array([1.0, -1.0])

  def choose(weights, obs, candidates):  # The candidate with the largest weights . a.
    del obs
    return bcq.argmax_index(candidates @ weights)

  policy = bcq.make_policy(cvae, net, choose, num_candidates=7)

  @jax.jit
  def run(key):
    k_vae, k_xi, k_act = jax.random.split(key, 3)
    params = bcq.PolicyParams(cvae=cvae.init(k_vae, obs, jnp.zeros((5, 2))),
                              perturbation=net.init(k_xi, obs, jnp.zeros((5, 2))),
                              choice=weights)
    candidates = bcq.sample_candidates(cvae, params.cvae, net, params.perturbation, obs,
                                       k_act, 7)
    return policy(params, k_act, obs), candidates

  action, candidates = run(jax.random.PRNGKey(4))
  assert candidates.shape == (7, 5, 2) and action.shape == (5, 2)
  assert float(jnp.min(jnp.std(candidates, axis=0))) > 0.0  # Distinct candidates.
  np.testing.assert_allclose(action @ weights, jnp.max(candidates @ weights, axis=0), rtol=1e-6)
  with pytest.raises(bcq.BCQError):
    bcq.make_policy(cvae, net, choose, num_candidates=0)


# --- BCQ-L losses ------------------------------------------------------------------------


def test_targets_do_not_bootstrap_at_terminals():
  next_qr = jnp.array([[5.0, 5.0], [7.0, 7.0]])
  next_qc = jnp.array([[1.0, 1.0], [2.0, 2.0]])
  index = jnp.array([1, 0])
  y_r, y_c = losses.targets(jnp.array([1.0, 1.0]), jnp.array([0.5, 0.5]),
                            jnp.array([0.0, 1.0]), 0.9, next_qr, next_qc, index)
  np.testing.assert_allclose(y_r, [1.0, 1.0 + 0.9 * 5.0])
  np.testing.assert_allclose(y_c, [0.5, 0.5 + 0.9 * 1.0])


def test_reward_and_cost_targets_read_the_same_chosen_candidate():
  # Candidate 0: high reward, cost 5; 1: low reward, no cost; 2: nothing, cost 9.
  q_r = jnp.array([[10.0], [1.0], [0.0]])
  q_c = jnp.array([[5.0], [0.0], [9.0]])
  for multiplier, chosen in ((0.0, 0), (0.5, 0), (10.0, 1)):
    index = losses.choose(q_r, q_c, multiplier, limit=1.0)
    np.testing.assert_array_equal(index, [chosen])
    y_r, y_c = losses.targets(jnp.zeros(1), jnp.zeros(1), jnp.ones(1), 1.0, q_r, q_c, index)
    # The cost target is that of the action taken, not the worst candidate's (OSRL's max).
    np.testing.assert_allclose([y_r[0], y_c[0]], [q_r[chosen, 0], q_c[chosen, 0]])
  np.testing.assert_array_equal(losses.choose(q_r, q_c, 0.0, 1.0, 'safe_argmax'), [1])
  with pytest.raises(bcq_lag.BCQLagConfigError):
    losses.choose(q_r, q_c, 0.0, 1.0, 'greedy')


def test_actor_loss_trades_reward_for_cost_and_is_normalised():
  q_r, q_c = jnp.array([1.0, 3.0]), jnp.array([2.0, 2.0])
  np.testing.assert_allclose(losses.actor_loss(q_r, q_c, 3.0, normalise=False), -(2.0 - 6.0))
  np.testing.assert_allclose(losses.actor_loss(q_r, q_c, 3.0), -(2.0 - 6.0) / 4.0)
  g_r, g_c = jax.grad(losses.actor_loss, argnums=(0, 1))(q_r, q_c, 3.0)
  np.testing.assert_allclose(g_r, [-1 / 8, -1 / 8])  # Ascend Q_r ...
  np.testing.assert_allclose(g_c, [3 / 8, 3 / 8])    # ... descend lambda Q_c.
  assert jax.grad(losses.actor_loss, argnums=2)(q_r, q_c, 3.0) == 0.0  # lambda is not trained here.


@pytest.mark.parametrize('kind,init', [('pid', 0.0), ('gradient', 1.0)])
def test_multiplier_grows_while_the_policy_cost_exceeds_the_limit(kind, init):
  lcfg = dataclasses.replace(bcq_lag.BCQLagConfig().lagrange, kind=kind, init=init,
                             learning_rate=1e-2)
  config = bcq_lag.BCQLagConfig(cost_threshold=1.0, lagrange=lcfg)
  state = lagrange.init(lcfg)
  start = float(lagrange.value(state, lcfg))
  violation = losses.cost_violation(jnp.array([1.5, 2.5]), config.limit())
  np.testing.assert_allclose(violation, 1.0)
  for _ in range(20):
    state = lagrange.update(state, violation, lcfg)
  high = float(lagrange.value(state, lcfg))
  assert high > start
  for _ in range(200):
    state = lagrange.update(state, losses.cost_violation(jnp.array([0.2]), 1.0), lcfg)
  assert float(lagrange.value(state, lcfg)) < high


def test_config_defaults_validation_and_multiplier_kinds():
  config = bcq_lag.BCQLagConfig()
  assert (config.phi, config.lmbda, config.num_sampled_actions, config.num_eval_actions) == (
      0.05, 0.75, 10, 10)
  pid = config.lagrange
  assert pid.kind == 'pid' and pid.pid == (0.1, 0.003, 0.001) and pid.max_value == 1e3
  assert float(lagrange.value(lagrange.init(pid), pid)) == 0.0  # OSRL's controller starts at 0.
  assert pid.learning_rate == 1e-5  # The CPQ authors' rate, for kind 'gradient'.
  with pytest.raises(bcq_lag.BCQLagConfigError, match='cost_threshold is None'):
    config.limit()
  for field, value in (('selection_rule', 'max'), ('phi', -1.0), ('lmbda', 1.5),
                       ('num_sampled_actions', 0), ('critic_hidden', ()),
                       ('cost_threshold', -1.0)):
    with pytest.raises(bcq_lag.BCQLagConfigError):
      bcq_lag.BCQLagConfig(**{field: value})
  # The launcher's registry builds it, with the discounted limit and command-line overrides;
  # the gradient multiplier follows log lambda, so it needs a positive init.
  made = registry.make_config('bcq_lag', {'lagrange.kind': 'gradient', 'lagrange.init': '1',
                                          'critic_hidden': '32x32'}, cost_threshold=20.0)
  assert (made.lagrange.kind, made.lagrange.init, made.lagrange.learning_rate,
          made.critic_hidden, made.limit()) == ('gradient', 1.0, 1e-5, (32, 32), 20.0)
  with pytest.raises(registry.ConfigOverrideError, match='init must be > 0'):
    registry.make_config('bcq_lag', {'lagrange.kind': 'gradient'})


def test_learner_refuses_a_missing_cost_threshold():
  builder = bcq_lag.BCQLagBuilder(bcq_lag.BCQLagConfig(), 2, 2)
  assert builder.data_selection == 'all'
  with pytest.raises(bcq_lag.BCQLagConfigError, match='cost_threshold'):
    builder.make_learner(iter(()), jax.random.PRNGKey(0))


# --- BCQ-L on the tiny CMDP ----------------------------------------------------------------

# Small one-layer networks (fewer ops to compile) and fast rates, so that 1200 updates
# suffice: tau 0.02 and PID gains 10x and 70x OSRL's (with their Ki = 0.003, lambda needs
# several thousand updates to pass 2, where this CMDP's reward and cost balance, and many
# more to settle). beta 0.1 keeps both action dimensions encoded by the tiny CVAE (see
# tests/test_cpq_learning.py).
# The learner's limit is 0.27, 10% under the CMDP's 0.3: a Lagrangian tracks its limit
# (lambda integrates the violation, so the cost oscillates about it), and a margin is what
# makes it end within the true limit.
LEARNER_LIMIT = 0.27
_TINY = dict(actor_hidden=(32,), critic_hidden=(32,), cvae_hidden=(32,), beta=0.1,
             batch_size=128, num_sampled_actions=5, num_eval_actions=5, tau=0.02,
             lagrange=dataclasses.replace(bcq_lag.BCQLagConfig().lagrange, pid=(1.0, 0.2, 0.001)),
             updates_per_call=50,
             cost_threshold=LEARNER_LIMIT)
_CALLS = 24


class _Replayable:
  """An iterator whose next batches can be set (to replay one after a restore)."""

  def __init__(self, iterator):
    self._iterator = iterator
    self.queue = []

  def __iter__(self):
    return self

  def __next__(self):
    return self.queue.pop(0) if self.queue else next(self._iterator)


@functools.lru_cache(maxsize=None)
def _trained():
  builder = bcq_lag.BCQLagBuilder(bcq_lag.BCQLagConfig(**_TINY), tiny_cmdp.OBSERVATION_SIZE,
                                  tiny_cmdp.ACTION_SIZE)
  iterator = _Replayable(tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(20_000, seed=0),
                                                 builder.iterator_batch_size, seed=0))
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  history = jax.device_get([learner.step() for _ in range(_CALLS)])
  return builder, learner, iterator, history


def _score(builder, params):
  policy = jax.jit(builder.make_evaluation_policy())
  return tiny_cmdp.score_policy(
      lambda obs: np.asarray(policy(params, jax.random.PRNGKey(7), jnp.asarray(obs))))


@pytest.mark.slow
def test_bcq_lag_ends_safe_inside_the_support():
  builder, learner, _, history = _trained()
  params = learner.get_variables(['policy'])[0]
  result = _score(builder, params)
  assert result['safe'] == 1.0, result                  # True cost <= the CMDP's 0.3.
  assert result['off_support'] == 0.0, result           # The rare +2 actions never tried.
  assert result['mean_cost'] > LEARNER_LIMIT - 0.05, result  # Not needlessly conservative.
  last = history[-1]
  # lambda passed 2, where Q_r - lambda Q_c = (1 + a0)(1 - lambda / 2) + ... turns to
  # favour lower a0, and the policy's estimated cost tracks the learner's limit.
  assert float(last['lagrange_multiplier']) > 2.0, last
  assert abs(float(last['q_cost_policy']) - LEARNER_LIMIT) < 0.03, last
  # The multiplier is what keeps it safe: the same networks choosing with lambda = 0
  # (BCQ's own selection) take the high-reward, unsafe candidates.
  unconstrained = params._replace(choice=params.choice[:2] + (jnp.zeros(()),))
  assert _score(builder, unconstrained)['mean_cost'] > tiny_cmdp.THRESHOLD + 0.1


@pytest.mark.slow
def test_safe_argmax_selection_with_the_trained_networks_is_safe():
  builder, learner, _, _ = _trained()
  safe_builder = bcq_lag.BCQLagBuilder(
      dataclasses.replace(builder.config, selection_rule='safe_argmax'),
      tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  result = _score(safe_builder, learner.get_variables(['policy'])[0])
  assert result['safe'] == 1.0 and result['off_support'] == 0.0, result


def test_metrics_are_finite_and_named():
  _, _, _, history = _trained()
  assert set(learning.METRICS) <= set(history[0])
  assert all(learning_utils.all_finite(m) for m in history)
  assert float(history[0]['lagrange_multiplier']) < float(history[-1]['lagrange_multiplier'])


@pytest.mark.slow
def test_save_restore_round_trip(tmp_path):
  builder, learner, iterator, _ = _trained()
  batch = next(iterator)
  ckpt = checkpointing.Checkpointer(str(tmp_path))
  ckpt.save(7, learner.save())
  iterator.queue = [batch]
  want = jax.device_get(learner.step())
  want_params = jax.device_get(learner.get_variables(['policy'])[0])
  step, state, _ = ckpt.restore_latest()
  assert step == 7
  learner.restore(state)  # Host numpy arrays from disk, as a resumed run gives them.
  assert int(learner.state.steps) == _CALLS * builder.config.updates_per_call
  iterator.queue = [batch]
  got = jax.device_get(learner.step())
  for name in want:
    np.testing.assert_allclose(got[name], want[name], rtol=1e-5, atol=1e-6, err_msg=name)
  got_params = jax.device_get(learner.get_variables(['policy'])[0])
  for x, y in zip(jax.tree_util.tree_leaves(want_params), jax.tree_util.tree_leaves(got_params)):
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
