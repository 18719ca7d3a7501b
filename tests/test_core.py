"""The shared core: Lagrange multipliers, checkpoints, loggers, networks, critics,
behaviour-policy files and the variable client."""

import glob
import os

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cpq_acme.acting import behaviour_policy
from cpq_acme.utils import checkpointing
from cpq_acme import core
from cpq_acme.learning import critics
from cpq_acme.learning import lagrange
from cpq_acme.learning import learning_utils
from cpq_acme.utils import loggers
from cpq_acme.learning import networks
from cpq_acme.utils import variable_utils


# ----------------------------------------------------------------------------- lagrange


def _run(config, violations, state=None):
  """Applies `lagrange.update` over `violations` inside one jitted scan; returns values."""
  state = lagrange.init(config) if state is None else state

  @jax.jit
  def scan(state, gs):
    def body(s, g):
      s = lagrange.update(s, g, config)
      return s, lagrange.value(s, config)
    return jax.lax.scan(body, state, gs)

  state, values = scan(state, jnp.asarray(violations, jnp.float32))
  return state, np.asarray(values)


def test_gradient_multiplier_grows_while_violated_and_shrinks_otherwise():
  config = lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=1e-2)
  np.testing.assert_allclose(lagrange.value(lagrange.init(config), config), 1.0, rtol=1e-6)
  state, up = _run(config, [0.5] * 50)
  assert np.all(np.diff(up) > 0) and up[0] > 1.0
  # Adam moves log lambda by about the learning rate per step.
  np.testing.assert_allclose(np.log(up[-1]), 50 * 1e-2, rtol=0.1)
  _, down = _run(config, [-0.5] * 200, state)
  assert down[-1] < up[-1] and down[-1] < 1.0
  # After Adam's momentum turns, it keeps shrinking.
  assert np.all(np.diff(down[60:]) < 0)


def test_gradient_multiplier_is_clipped():
  config = lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=1.0,
                                   min_log=-2.0, max_log=3.0, max_value=10.0)
  state, up = _run(config, [1.0] * 20)
  np.testing.assert_allclose(state.log_lambda, 3.0)
  np.testing.assert_allclose(up[-1], 10.0)  # exp(3) > max_value.
  state, down = _run(config, [-1.0] * 40, state)
  np.testing.assert_allclose(state.log_lambda, -2.0)
  np.testing.assert_allclose(down[-1], np.exp(-2.0), rtol=1e-5)


def test_pid_multiplier_follows_the_formula():
  config = lagrange.LagrangeConfig(kind='pid', init=0.5, pid=(0.1, 0.01, 0.5))
  # Hand-computed: I <- max(0, I + Ki g); lam = max(0, Kp g + I + Kd max(0, g - g_prev)).
  #   g=2:    I=0.52  lam=0.2+0.52+0.5*2 = 1.72
  #   g=3:    I=0.55  lam=0.3+0.55+0.5*1 = 1.35
  #   g=1:    I=0.56  lam=0.1+0.56       = 0.66
  #   g=-4:   I=0.52  lam=-0.4+0.52      = 0.12
  #   g=-100: I=0     lam=max(0, -10)    = 0
  #   g=0.5:  I=0.005 lam=0.05+0.005+0.5*100.5 = 50.305
  state, values = _run(config, [2.0, 3.0, 1.0, -4.0, -100.0, 0.5])
  np.testing.assert_allclose(values, [1.72, 1.35, 0.66, 0.12, 0.0, 50.305], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(state.integral, 0.005, rtol=1e-5)
  np.testing.assert_allclose(state.previous, 0.5)


def test_pid_multiplier_is_clipped_to_max_value():
  config = lagrange.LagrangeConfig(kind='pid', init=0.0, pid=(1.0, 0.0, 0.0), max_value=5.0)
  _, values = _run(config, [100.0, 3.0, -3.0])
  np.testing.assert_allclose(values, [5.0, 3.0, 0.0], rtol=1e-5)


def test_unknown_multiplier_kind_is_a_one_line_error():
  with pytest.raises(ValueError, match="unknown Lagrange multiplier kind 'adam'") as e:
    lagrange.LagrangeConfig(kind='adam')
  assert '\n' not in str(e.value)


# ----------------------------------------------------------------------------- checkpointing


def _state(seed):
  config = lagrange.LagrangeConfig()
  s = lagrange.init(config)  # A real pytree: NamedTuples, an optax state, device arrays.
  return {'lagrange': s._replace(log_lambda=jnp.float32(seed)),
          'w': jnp.arange(6.0).reshape(2, 3) * seed, 'step': jnp.int32(seed)}


def test_checkpoint_round_trip_and_max_to_keep(tmp_path):
  ckpt = checkpointing.Checkpointer(str(tmp_path / 'ckpt'), max_to_keep=2)
  assert ckpt.restore_latest() is None and ckpt.latest_step() is None
  for step in (10, 20, 30, 40, 1000):
    ckpt.save(step, _state(step), {'counters': {'env_steps': step}})
  files = sorted(os.listdir(ckpt.directory))
  assert files == ['ckpt_000000000040.pkl', 'ckpt_000000001000.pkl']  # No .tmp left behind.
  assert ckpt.latest_step() == 1000
  step, state, extra = ckpt.restore_latest()
  assert step == 1000 and extra == {'counters': {'env_steps': 1000}}
  want = _state(1000)
  assert jax.tree_util.tree_structure(state) == jax.tree_util.tree_structure(want)
  for got, exp in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(want)):
    assert isinstance(got, np.ndarray) and got.dtype == np.asarray(exp).dtype
    np.testing.assert_array_equal(got, exp)
  # A second Checkpointer over the same directory resumes from the same place.
  assert checkpointing.Checkpointer(ckpt.directory).restore_latest()[0] == 1000
  # Any kept step restores by number; a step not kept is a one-line error.
  assert ckpt.steps() == [40, 1000]
  step, state, _ = ckpt.restore(40)
  assert step == 40 and int(state['step']) == 40
  with pytest.raises(checkpointing.CorruptCheckpointError, match=r'no checkpoint of step 30; '
                     r'it has \[40, 1000\]'):
    ckpt.restore(30)


def test_a_kept_checkpoint_outlives_pruning_and_replaces_its_step_whole(tmp_path):
  ckpt = checkpointing.Checkpointer(str(tmp_path / 'ckpt'), max_to_keep=1)
  kept_dir = str(tmp_path / 'kept')
  ckpt.save(10, _state(10))
  assert ckpt.keep(10, kept_dir) == os.path.join(kept_dir, 'ckpt_000000000010.pkl')
  ckpt.save(20, _state(20))  # Prunes 10 from ckpt/, not from kept/.
  assert ckpt.steps() == [20]
  # A stale temporary file of an interrupted keep is replaced; no .tmp is left behind.
  with open(os.path.join(kept_dir, 'ckpt_000000000020.pkl.tmp'), 'wb') as f:
    f.write(b'partial')
  ckpt.keep(20, kept_dir)
  assert sorted(os.listdir(kept_dir)) == ['ckpt_000000000010.pkl', 'ckpt_000000000020.pkl']
  kept = checkpointing.Checkpointer(kept_dir)
  assert kept.steps() == [10, 20] and int(kept.restore(10)[1]['step']) == 10
  ckpt.save(20, _state(21))  # The same step saved again: keeping it replaces the copy.
  ckpt.keep(20, kept_dir)
  assert int(kept.restore(20)[1]['step']) == 21


def test_partial_write_is_never_restored(tmp_path):
  ckpt = checkpointing.Checkpointer(str(tmp_path), max_to_keep=3)
  ckpt.save(5, _state(5))
  # A crash during a later save leaves only its temporary file: it is ignored.
  with open(os.path.join(str(tmp_path), 'ckpt_000000000009.pkl.tmp'), 'wb') as f:
    f.write(b'\x80\x05partial')
  assert ckpt.latest_step() == 5
  assert ckpt.restore_latest()[0] == 5


@pytest.mark.parametrize('damage', ['truncate', 'garbage', 'empty'])
def test_corrupt_checkpoint_raises_one_line_error(tmp_path, damage):
  ckpt = checkpointing.Checkpointer(str(tmp_path))
  path = ckpt.save(7, _state(7))
  data = open(path, 'rb').read()
  with open(path, 'wb') as f:
    f.write({'truncate': data[:len(data) // 2], 'garbage': b'not a pickle at all' * 10,
             'empty': b''}[damage])
  with pytest.raises(checkpointing.CorruptCheckpointError, match='cannot read checkpoint') as e:
    ckpt.restore_latest()
  assert '\n' not in str(e.value)


# ----------------------------------------------------------------------------- loggers


def test_csv_logger_writes_header_rows_and_widens(tmp_path):
  import csv
  log = loggers.CSVLogger(str(tmp_path), 'train')
  log.write({'step': 1, 'loss': jnp.float32(0.5)})
  log.write({'step': 2, 'loss': np.float64(0.25)})
  log.write({'step': 3, 'loss': 0.125, 'alpha': jnp.asarray(0.1)})  # A new column.
  log.close()
  with open(tmp_path / 'train.csv', newline='') as f:
    rows = list(csv.reader(f))
  assert rows[0] == ['step', 'loss', 'alpha']
  assert [[float(x) if x else None for x in r] for r in rows[1:]] == [
      [1.0, 0.5, None], [2.0, 0.25, None], [3.0, 0.125, pytest.approx(0.1)]]
  # Reopening appends under the existing header.
  log = loggers.CSVLogger(str(tmp_path), 'train')
  log.write({'step': 4, 'loss': 1.0, 'alpha': 2.0})
  with open(tmp_path / 'train.csv', newline='') as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 4 and rows[-1] == {'step': '4.0', 'loss': '1.0', 'alpha': '2.0'}


def test_append_row_writes_the_header_once_in_the_fields_order(tmp_path):
  import csv
  path = str(tmp_path / 'new' / 'ledger.csv')  # Its folder is made too.
  loggers.append_row(path, ('b', 'a'), {'a': 1, 'b': 2})
  loggers.append_row(path, ('b', 'a'), {'b': 3, 'a': 4})
  with open(path, newline='') as f:
    assert list(csv.reader(f)) == [['b', 'a'], ['2', '1'], ['3', '4']]
  for wrong in ({'a': 5}, {'a': 5, 'b': 6, 'c': 7}):  # A missing or an unknown field.
    with pytest.raises(ValueError, match='a row with fields'):
      loggers.append_row(path, ('b', 'a'), wrong)
  with open(path, newline='') as f:
    assert len(f.readlines()) == 3  # Nothing half-written.
  with pytest.raises(ValueError, match='holds a table of other columns'):
    loggers.append_row(path, ('b', 'c'), {'b': 5, 'c': 6})  # Another table's rows.
  with open(path, newline='') as f:
    assert len(f.readlines()) == 3


def test_a_runs_logs_are_kept_without_its_checkpoints_and_read_back(tmp_path):
  run, kept = tmp_path / 'run', tmp_path / 'results' / 'cpq_seed0'
  assert loggers.last_logged_step(str(run)) == 0  # Nothing yet.
  log = loggers.CSVLogger(str(run), 'evaluation')
  for step in (5000, 10000):
    log.write({'episode_return': 1.0, 'learner_steps': step})
  log.close()
  (run / 'run.json').write_text('{}')
  (run / 'checkpoints').mkdir()
  assert loggers.keep_run_logs(str(run), str(kept)) == str(kept)
  assert sorted(os.listdir(kept)) == ['evaluation.csv', 'run.json']  # No learner.csv yet.
  assert loggers.last_logged_step(str(kept)) == 10000
  assert loggers.last_logged_step(str(kept), step_key='missing') == 0


def test_tensorboard_logger_writes_scalars(tmp_path):
  import tensorflow as tf
  log = loggers.make_default_logger(str(tmp_path), 'learner', step_key='env_steps')
  log.write({'env_steps': 100, 'loss': jnp.float32(1.5)})
  log.write({'env_steps': 200, 'loss': 0.5, 'q': 3.0})
  log.close()
  assert os.path.exists(tmp_path / 'learner.csv')
  files = glob.glob(str(tmp_path / 'tensorboard' / 'learner' / 'events.out.tfevents.*'))
  assert len(files) == 1
  scalars = []
  for event in tf.compat.v1.train.summary_iterator(files[0]):
    for v in event.summary.value:
      scalars.append((event.step, v.tag, float(tf.make_ndarray(v.tensor))))
  assert sorted(scalars) == [(100, 'loss', 1.5), (200, 'loss', 0.5), (200, 'q', 3.0)]


# ----------------------------------------------------------------------------- networks, critics


def test_tanh_gaussian_log_prob_matches_the_sample():
  policy, params = _policy_params()
  obs = np.random.default_rng(1).normal(size=(64, 5)).astype(np.float32)
  dist = jax.jit(policy.apply)(params, obs)
  assert dist.mean.shape == (64, 3) and dist.log_std.shape == (64, 3)
  assert np.all(dist.log_std >= networks.LOG_STD_MIN) and np.all(dist.log_std <= networks.LOG_STD_MAX)
  action, log_prob = jax.jit(networks.tanh_gaussian_sample)(dist, jax.random.PRNGKey(3))
  assert action.shape == (64, 3) and log_prob.shape == (64,)
  assert np.all(np.abs(action) <= 1.0)
  inner = np.max(np.abs(action), axis=-1) < 0.99  # Away from the clipped bounds.
  assert inner.sum() > 10
  np.testing.assert_allclose(jax.jit(networks.tanh_gaussian_log_prob)(dist, action)[inner],
                             log_prob[inner], atol=2e-3, rtol=1e-3)
  # An independent reference: the change of variables written out directly.
  mean = np.asarray(dist.mean, np.float64)[inner]
  std = np.exp(np.asarray(dist.log_std, np.float64))[inner]
  a = np.asarray(action, np.float64)[inner]
  u = np.arctanh(a)
  ref = np.sum(-0.5 * ((u - mean) / std)**2 - np.log(std) - 0.5 * np.log(2 * np.pi)
               - np.log(1 - a**2), axis=-1)
  np.testing.assert_allclose(np.asarray(log_prob)[inner], ref, atol=2e-3, rtol=1e-3)
  np.testing.assert_allclose(networks.tanh_gaussian_mode(dist), np.tanh(dist.mean), atol=1e-6)


def test_critic_ensemble_and_deterministic_actor_shapes():
  critic = networks.critic_ensemble(3, hidden=(8, 8), name='qr')
  obs, act = jnp.ones((7, 4)), jnp.zeros((7, 2))
  params = jax.jit(critic.init)(jax.random.PRNGKey(0), obs, act)
  q = jax.jit(critic.apply)(params, obs, act)
  assert q.shape == (3, 7)
  assert sorted({m.split('/')[0] for m in params}) == ['qr_0', 'qr_1', 'qr_2']
  assert not np.allclose(q[0], q[1])  # Independent heads.
  actor = networks.deterministic_actor(2, hidden=(8,))
  a = jax.jit(lambda k, o: actor.apply(actor.init(k, o), o * 100.0))(jax.random.PRNGKey(0), obs)
  assert a.shape == (7, 2) and np.all(np.abs(a) <= 1.0)


def test_multi_action_critic_pairs_each_state_with_its_actions():
  critic = networks.multi_action_critic(2, (8,), name='critic')
  obs = jax.random.normal(jax.random.PRNGKey(0), (4, 3))
  actions = jax.random.uniform(jax.random.PRNGKey(1), (5, 4, 2))
  params = critic.init(jax.random.PRNGKey(2), obs, actions[0])
  # The plain ensemble's parameters (names, shapes and values).
  plain = networks.critic_ensemble(2, (8,), name='critic')
  assert jax.tree_util.tree_all(jax.tree_util.tree_map(
      np.array_equal, params, plain.init(jax.random.PRNGKey(2), obs, actions[0])))
  q = critic.apply(params, obs, actions)
  assert q.shape == (2, 5, 4)
  np.testing.assert_array_equal(critic.apply(params, obs, actions[0]),
                                plain.apply(params, obs, actions[0]))
  for i in range(5):
    np.testing.assert_allclose(q[:, i], plain.apply(params, obs, actions[i]), rtol=1e-6)
  more = jnp.broadcast_to(actions, (3,) + actions.shape)                    # [3, 5, B, A]
  np.testing.assert_allclose(critic.apply(params, obs, more)[:, 2], q, rtol=1e-6)


def test_soft_update():
  target = {'a': jnp.zeros(3)}
  online = {'a': jnp.ones(3)}
  np.testing.assert_allclose(networks.soft_update(target, online, 0.25)['a'], 0.25)


def test_critic_helpers():
  np.testing.assert_allclose(critics.td_target(jnp.array([1.0, 1.0]), jnp.array([1.0, 0.0]), 0.9,
                                               jnp.array([10.0, 10.0])), [10.0, 1.0])
  q = jnp.array([[1.0, 5.0], [3.0, 2.0]])
  np.testing.assert_allclose(critics.ensemble_min(q), [1.0, 2.0])
  np.testing.assert_allclose(critics.ensemble_max(q), [3.0, 5.0])
  target = jnp.array([0.0, 1.0])
  np.testing.assert_allclose(critics.regression_loss(q, target), 0.5 * np.mean((q - target)**2))
  # The target carries no gradient.
  grad = jax.grad(lambda t: critics.regression_loss(q, t))(target)
  np.testing.assert_array_equal(grad, 0.0)


# ----------------------------------------------------------------------------- gradient steps


def test_gradient_step_is_value_and_grad_then_the_optimiser_step():
  def loss_fn(params, x, scale):
    loss = scale * jnp.sum(jnp.square(params['w'] - x))
    return loss, {'twice': 2.0 * loss}

  params, x = {'w': jnp.array([1.0, -2.0])}, jnp.array([0.5, 0.5])
  optimizer = optax.sgd(0.1)
  new, _, (loss, aux) = learning_utils.gradient_step(
      loss_fn, params, optimizer.init(params), optimizer, x, 3.0, has_aux=True)
  # loss = 3 (0.25 + 6.25) = 19.5 at the old params; grad = 6 (w - x) = (3, -15).
  np.testing.assert_allclose(loss, 19.5)
  np.testing.assert_allclose(aux['twice'], 39.0)
  np.testing.assert_allclose(new['w'], [1.0 - 0.3, -2.0 + 1.5], rtol=1e-6)
  # The same as jax.value_and_grad then apply_gradients, with an Adam state carried on.
  adam = optax.adam(0.01)
  state = adam.init(params)
  p1, s1, l1 = learning_utils.gradient_step(lambda p: loss_fn(p, x, 1.0)[0], params, state, adam)
  l2, grads = jax.value_and_grad(lambda p: loss_fn(p, x, 1.0)[0])(params)
  p2, s2 = learning_utils.apply_gradients(adam, grads, state, params)
  assert float(l1) == float(l2)
  for a, b in zip(jax.tree_util.tree_leaves((p1, s1)), jax.tree_util.tree_leaves((p2, s2))):
    np.testing.assert_array_equal(a, b)


def test_regression_step_moves_the_critics_towards_the_target():
  critic = networks.critic_ensemble(2, (16,), name='q')
  obs, act = jnp.ones((8, 3)), jnp.zeros((8, 2))
  target = jnp.full((8,), 5.0)
  params = critic.init(jax.random.PRNGKey(0), obs, act)
  start = critics.regression_loss(critic.apply(params, obs, act), target)
  optimizer = optax.adam(1e-2)
  opt_state = optimizer.init(params)
  step = jax.jit(lambda p, s: critics.regression_step(critic, p, s, optimizer, obs, act, target))
  params, opt_state, first = step(params, opt_state)
  np.testing.assert_allclose(first, start, rtol=1e-6)   # The loss at the old params.
  for _ in range(20):
    params, opt_state, loss = step(params, opt_state)
  assert float(loss) < 0.5 * float(first)


def test_init_params_splits_one_key_per_network_in_order():
  seen = []

  def init(k, obs, act):
    seen.append((obs.shape, act.shape))
    return k

  key = jax.random.PRNGKey(4)
  params, rest = learning_utils.init_params(key, 5, 3, init, init, init)
  expected = jax.random.split(key, 4)
  for got, want in zip(params + [rest], expected):
    np.testing.assert_array_equal(got, want)
  assert seen == [((1, 5), (1, 3))] * 3


# ----------------------------------------------------------------------------- behaviour policy


def _policy_params(obs_size=5, act_size=3, hidden=(16, 8)):
  """A policy and its parameters, perturbed so that means and stds are far from 0 and 1."""
  policy = networks.policy_network(act_size, hidden)
  params = jax.jit(policy.init)(jax.random.PRNGKey(0), jnp.zeros((1, obs_size)))
  rng = np.random.default_rng(1)
  params = jax.tree_util.tree_map(
      lambda p: (np.asarray(p) + 0.5 * rng.standard_normal(p.shape)).astype(np.float32), params)
  return policy, params


def _metadata(obs_size=5, act_size=3, hidden=(16, 8)):
  return {'domain': 'cheetah', 'kind': 'safe', 'observation_size': obs_size,
          'action_size': act_size, 'hidden': list(hidden)}


def test_behaviour_policy_numpy_inference_equals_haiku(tmp_path):
  policy, params = _policy_params()
  path = str(tmp_path / 'policies' / 'cheetah_safe.npz')
  behaviour_policy.save(path, params, _metadata())
  assert os.listdir(tmp_path / 'policies') == ['cheetah_safe.npz']  # No temporary left.
  loaded = behaviour_policy.load(path, observation_size=5, action_size=3)
  assert loaded.metadata == _metadata() and tuple(loaded.hidden) == (16, 8)
  for module, leaves in params.items():
    for name, value in leaves.items():
      np.testing.assert_array_equal(loaded.params[module][name], np.asarray(value))

  obs = np.random.default_rng(0).normal(size=(32, 5)).astype(np.float32)
  dist = jax.jit(policy.apply)(params, obs)
  np.testing.assert_allclose(loaded.mode(obs), np.tanh(dist.mean), atol=1e-5)
  # The same noise gives the same sample.
  noise = np.random.default_rng(7).standard_normal((32, 3)).astype(np.float32)
  np.testing.assert_allclose(loaded.sample(obs, np.random.default_rng(7)),
                             np.tanh(dist.mean + np.exp(dist.log_std) * noise), atol=1e-5)
  # The sample distribution's mean matches that of the JAX sampler.
  one = obs[:1]
  many = np.repeat(one, 20000, axis=0)
  np_mean = loaded.sample(many, np.random.default_rng(1)).mean(axis=0)
  jax_actions, _ = jax.jit(lambda p, o, k: networks.tanh_gaussian_sample(policy.apply(p, o), k))(
      params, many, jax.random.PRNGKey(5))
  np.testing.assert_allclose(np_mean, np.mean(jax_actions, axis=0), atol=0.03)
  actions = loaded.sample(obs, np.random.default_rng(2))
  assert actions.dtype == np.float32 and np.all(np.abs(actions) <= 1.0)


def test_behaviour_policy_under_a_torque_budget_scales_every_action(tmp_path):
  """metadata action_scale k (a policy trained in environments.load(action_scale=k)):
  mode, sample and sample_with_noise give k times the unscaled actions."""
  _, params = _policy_params()
  plain_path, scaled_path = str(tmp_path / 'plain.npz'), str(tmp_path / 'scaled.npz')
  behaviour_policy.save(plain_path, params, _metadata())
  behaviour_policy.save(scaled_path, params, {**_metadata(), 'action_scale': 0.25})
  plain, scaled = behaviour_policy.load(plain_path), behaviour_policy.load(scaled_path)
  assert plain.action_scale == 1.0 and scaled.action_scale == 0.25
  obs = np.random.default_rng(0).normal(size=(16, 5)).astype(np.float32)
  noise = np.random.default_rng(1).standard_normal((16, 3)).astype(np.float32)
  np.testing.assert_allclose(scaled.mode(obs), 0.25 * plain.mode(obs), rtol=1e-6)
  np.testing.assert_allclose(scaled.sample(obs, np.random.default_rng(2)),
                             0.25 * plain.sample(obs, np.random.default_rng(2)), rtol=1e-6)
  np.testing.assert_allclose(scaled.sample_with_noise(obs, noise),
                             0.25 * plain.sample_with_noise(obs, noise), rtol=1e-6)
  assert np.all(np.abs(scaled.sample(obs, np.random.default_rng(3))) <= 0.25)


def test_behaviour_policy_log_prob_is_the_haiku_density_and_integrates_to_one(tmp_path):
  policy, params = _policy_params()
  plain_path, scaled_path = str(tmp_path / 'plain.npz'), str(tmp_path / 'scaled.npz')
  behaviour_policy.save(plain_path, params, _metadata())
  behaviour_policy.save(scaled_path, params, {**_metadata(), 'action_scale': 0.25})
  plain, scaled = behaviour_policy.load(plain_path), behaviour_policy.load(scaled_path)
  obs = np.random.default_rng(0).normal(size=(64, 5)).astype(np.float32)
  actions = plain.sample(obs, np.random.default_rng(1))
  reference = networks.tanh_gaussian_log_prob(policy.apply(params, obs), actions)
  unsaturated = np.all(np.abs(actions) < 0.99, axis=-1)  # JAX's float32 clip differs there.
  assert unsaturated.mean() > 0.5
  np.testing.assert_allclose(plain.log_prob(obs, actions)[unsaturated],
                             np.asarray(reference)[unsaturated], rtol=1e-3, atol=1e-3)
  # Under a torque budget k the density of k * a is that of a, less A log k.
  np.testing.assert_allclose(scaled.log_prob(obs, 0.25 * actions),
                             plain.log_prob(obs, actions) - 3 * np.log(0.25), rtol=1e-6)
  assert np.all(scaled.log_prob(obs, np.full((64, 3), 0.3)) == -np.inf)  # Beyond k.
  # A density: E_uniform[pi(a | s)] * volume = 1, at the state least saturated (a density
  # piled at the box's edges makes the uniform estimate's variance large).
  least = np.argmin(np.max(np.abs(plain.mode(obs)), axis=-1))
  one = np.repeat(obs[least:least + 1], 400_000, axis=0)
  uniform = np.random.default_rng(2).uniform(-0.25, 0.25, (400_000, 3))
  mass = np.mean(np.exp(scaled.log_prob(one, uniform))) * 0.5**3
  assert abs(mass - 1.0) < 0.05, mass


def test_behaviour_mixture_takes_each_policy_with_its_probability(tmp_path):
  _, params = _policy_params()
  safe_path, unsafe_path = str(tmp_path / 'safe.npz'), str(tmp_path / 'unsafe.npz')
  behaviour_policy.save(safe_path, params, {**_metadata(), 'action_scale': 0.25})
  shifted = jax.tree_util.tree_map(lambda x: x + 0.5, params)  # Another policy.
  behaviour_policy.save(unsafe_path, shifted, _metadata())
  safe, unsafe = behaviour_policy.load(safe_path), behaviour_policy.load(unsafe_path)
  obs = jnp.asarray(np.random.default_rng(0).normal(size=(4000, 5)), jnp.float32)
  key = jax.random.PRNGKey(7)
  k_safe, k_unsafe, _ = jax.random.split(key, 3)
  a_safe = behaviour_policy.jax_policy(safe)(safe.params, k_safe, obs)
  a_unsafe = behaviour_policy.jax_policy(unsafe)(unsafe.params, k_unsafe, obs)
  assert np.all(np.abs(a_safe) <= 0.25) and np.abs(a_unsafe).max() > 0.25  # Scales kept.
  both = (safe.params, unsafe.params)
  for p, share in ((0.0, 0.0), (1.0, 1.0), (0.3, 0.3)):
    mixed = jax.jit(behaviour_policy.jax_mixture(safe, unsafe, p))(both, key, obs)
    from_unsafe = np.all(np.isclose(mixed, a_unsafe, atol=1e-5), axis=-1)  # jit's rounding.
    from_safe = np.all(np.isclose(mixed, a_safe, atol=1e-5), axis=-1)
    assert np.all(from_unsafe != from_safe)  # Each row wholly one policy's action.
    assert abs(from_unsafe.mean() - share) < 0.03, (p, from_unsafe.mean())


def test_behaviour_policy_file_errors(tmp_path):
  _, params = _policy_params()
  path = str(tmp_path / 'p.npz')
  with pytest.raises(behaviour_policy.PolicyFileError, match='not found') as e:
    behaviour_policy.load(path)
  assert '\n' not in str(e.value)
  behaviour_policy.save(path, params, _metadata())
  with pytest.raises(behaviour_policy.PolicyFileError, match='observation_size 5') as e:
    behaviour_policy.load(path, observation_size=17, action_size=3)
  assert '\n' not in str(e.value)
  with pytest.raises(behaviour_policy.PolicyFileError, match='action_size 3') as e:
    behaviour_policy.load(path, observation_size=5, action_size=6)
  assert '\n' not in str(e.value)
  bad = tmp_path / 'bad.npz'
  bad.write_bytes(b'this is not an npz file')
  with pytest.raises(behaviour_policy.PolicyFileError, match='cannot read') as e:
    behaviour_policy.load(str(bad))
  assert '\n' not in str(e.value)


# ----------------------------------------------------------------------------- variable client


class _CountingSource(core.VariableSource):
  """A variable source whose 'policy' changes every time it is read."""

  def __init__(self):
    self.reads = 0

  def get_variables(self, names):
    self.reads += 1
    return [{'version': self.reads} for _ in names]


def test_variable_client_refreshes_every_update_period():
  source = _CountingSource()
  client = variable_utils.VariableClient(source, 'policy', update_period=3)
  assert source.reads == 1 and client.params == {'version': 1}  # Pulled on construction.
  client.update()
  client.update()
  assert client.params == {'version': 1}
  client.update()
  assert client.params == {'version': 2}
  client.update_and_wait()
  assert client.params == {'version': 3}
  # Given initial parameters it does not pull until asked; without a source it keeps them.
  lazy = variable_utils.VariableClient(source, initial={'version': 0})
  assert lazy.params == {'version': 0} and source.reads == 3
  detached = variable_utils.VariableClient(None, initial={'x': 1})
  detached.update_and_wait()
  assert detached.params == {'x': 1}


def test_clip_to_value_range_is_the_range_of_a_discounted_sum():
  y = jnp.array([-3.0, 0.5, 99.0, 650.0])
  np.testing.assert_allclose(critics.clip_to_value_range(y, 0.99), [0.0, 0.5, 99.0, 100.0],
                             rtol=1e-6)
  np.testing.assert_allclose(critics.clip_to_value_range(y, 0.9, -1.0, 2.0),
                             [-3.0, 0.5, 20.0, 20.0], rtol=1e-6)


def test_placeholder_states_have_the_first_states_shapes_and_compile_nothing():
  """A learner made inside `placeholder_states()` (a saved run's, restored at once) has
  zeros in its first state's every leaf shape and dtype, and after a restore it is the
  learner it was saved from."""
  from cpq_acme.agents import registry
  config_cls, builder_cls, _ = registry.get('cpq')
  builder = builder_cls(config_cls(hidden=(8,), cvae_hidden=(8,), cost_threshold=1.0), 3, 2)
  real = builder.make_learner(None, jax.random.PRNGKey(0))
  with learning_utils.placeholder_states():
    placeholder = builder.make_learner(None, jax.random.PRNGKey(0))
  saved, blank = jax.device_get(real.save()), jax.device_get(placeholder.save())
  assert jax.tree_util.tree_structure(saved) == jax.tree_util.tree_structure(blank)
  for x, y in zip(jax.tree_util.tree_leaves(saved), jax.tree_util.tree_leaves(blank)):
    assert np.shape(x) == np.shape(y) and np.asarray(x).dtype == np.asarray(y).dtype
    assert not np.any(y)
  assert any(np.any(x) for x in jax.tree_util.tree_leaves(saved))
  placeholder.restore(saved)
  for x, y in zip(jax.tree_util.tree_leaves(saved),
                  jax.tree_util.tree_leaves(jax.device_get(placeholder.save()))):
    np.testing.assert_array_equal(x, y)
  # Outside the context a learner is initialised again.
  again = builder.make_learner(None, jax.random.PRNGKey(0))
  for x, y in zip(jax.tree_util.tree_leaves(saved),
                  jax.tree_util.tree_leaves(jax.device_get(again.save()))):
    np.testing.assert_array_equal(x, y)


def test_an_unmarked_test_compiles_at_xlas_default():
  """Without conftest's `quick_compile` marker a test's compilations keep XLA's defaults."""
  from jax._src import compiler
  options = compiler.get_compile_options(1, 1)
  assert not any(k == 'xla_backend_optimization_level' for k, _ in options.env_option_overrides)
