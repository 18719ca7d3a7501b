"""SAC and SAC-Lagrangian learn a one-step task whose (constrained) optimum is known.

The task: one state, one action a in [-1, 1], reward -(a - 0.8)^2, cost (a + 1) / 2,
every step terminal (discount 0), so Q_r(a) = r(a) and Q_c(a) = c(a). Plain SAC must
find a = 0.8 (cost 0.9). With the limit E[Q_c] <= 0.6 the optimum is a = 0.2 on the
boundary, where the KKT multiplier is lambda* = 2 (0.8 - 0.2) / 0.5 = 2.4.
"""

import pytest
import jax
import jax.numpy as jnp
import numpy as np
from cpq_acme.utils import checkpointing
from cpq_acme.learning import lagrange
from cpq_acme import types
from cpq_acme.agents import sac

LIMIT = 0.6
CALLS = 40


def _reward(a):
  return -(a - 0.8)**2


def _cost(a):
  return (a + 1.0) / 2.0


def _iterator(batch: int, seed: int = 0):
  """Endless numpy batches of uniformly random actions in the one state."""
  rng = np.random.default_rng(seed)
  while True:
    obs = np.zeros((batch, 1), np.float32)
    a = rng.uniform(-1.0, 1.0, (batch, 1)).astype(np.float32)
    yield types.Transition(obs, a, _reward(a[:, 0]), _cost(a[:, 0]),
                           np.zeros(batch, np.float32), obs)


def _config(**kw):
  return sac.SACConfig(
      hidden=(32, 32), batch_size=64, updates_per_call=50, init_alpha=0.1,
      actor_learning_rate=3e-3, critic_learning_rate=3e-3, alpha_learning_rate=3e-3,
      lagrange=lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=2e-2), **kw)


def _train(config, calls=CALLS):
  builder = sac.builder.SACBuilder(config, observation_size=1, action_size=1)
  learner = builder.make_learner(_iterator(builder.iterator_batch_size), jax.random.PRNGKey(0))
  evaluate = jax.jit(builder.make_evaluation_policy())
  history = []
  for i in range(calls):
    metrics = learner.step()
    if i < calls - 5:
      continue
    (params,) = learner.get_variables(['policy'])
    history.append((float(evaluate(params, None, jnp.zeros((1, 1)))[0, 0]),
                    {k: float(v) for k, v in metrics.items()}))
  return builder, learner, history


@pytest.mark.slow
def test_sac_finds_the_best_action_and_checkpoints():
  config = _config()
  assert not config.constrained
  builder, learner, history = _train(config)
  action, metrics = history[-1]
  assert int(learner.state.steps) == CALLS * config.updates_per_call
  assert abs(action - 0.8) < 0.05, history[-5:]
  assert _cost(action) > LIMIT + 0.2  # The unconstrained optimum violates the limit.
  assert all(np.isfinite(v) for v in metrics.values())
  assert metrics['lagrange_multiplier'] == 0.0 and metrics['cost_critic_loss'] == 0.0
  # The behaviour policy samples around the mode.
  (params,) = learner.get_variables(['policy'])
  samples = jax.jit(builder.make_behaviour_policy())(
      params, jax.random.PRNGKey(1), jnp.zeros((2000, 1)))
  assert samples.shape == (2000, 1) and np.all(np.abs(samples) <= 1.0)
  assert abs(float(np.mean(samples)) - 0.8) < 0.1 and float(np.std(samples)) > 0.01

  # Variables handed out survive the next (donating) update.
  before = jax.tree_util.tree_map(np.array, params)
  learner.step()
  for got, want in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(before)):
    np.testing.assert_array_equal(np.asarray(got), want)

  # save -> checkpoint file -> restore gives back the exact state, and training continues.
  import tempfile
  with tempfile.TemporaryDirectory() as d:
    ckpt = checkpointing.Checkpointer(d)
    ckpt.save(1, learner.save())
    saved_policy = jax.tree_util.tree_map(np.array, learner.state.policy_params)
    saved_steps = int(learner.state.steps)
    learner.step()
    assert int(learner.state.steps) == saved_steps + config.updates_per_call
    learner.restore(ckpt.restore_latest()[1])
  assert int(learner.state.steps) == saved_steps
  for got, want in zip(jax.tree_util.tree_leaves(learner.state.policy_params),
                       jax.tree_util.tree_leaves(saved_policy)):
    np.testing.assert_array_equal(np.asarray(got), want)
  learner.step()
  assert int(learner.state.steps) == saved_steps + config.updates_per_call


@pytest.mark.slow
def test_sac_lagrangian_respects_the_cost_limit():
  config = _config(cost_limit=LIMIT)
  assert config.constrained
  builder, learner, history = _train(config)
  actions = np.array([a for a, _ in history[-5:]])
  final = history[-1][1]
  # It ends at the constrained optimum a = 0.2, within the limit (up to the dual's jitter).
  np.testing.assert_allclose(actions, 0.2, atol=0.06)
  assert np.all(_cost(actions) <= LIMIT + 0.02), actions
  assert abs(final['q_cost_policy'] - LIMIT) < 0.03
  # The multiplier has grown from its initial 1.0 towards lambda* = 2.4.
  lam = float(lagrange.value(learner.state.lagrange, config.lagrange))
  assert 1.5 < lam < 4.0, lam
  assert final['cost_critic_loss'] < 1e-2
  # The stochastic behaviour policy's expected cost is within the limit too.
  (params,) = learner.get_variables(['policy'])
  samples = builder.make_behaviour_policy()(params, jax.random.PRNGKey(2), jnp.zeros((4000, 1)))
  assert float(np.mean(_cost(np.asarray(samples)))) <= LIMIT + 0.02



@pytest.mark.slow
def test_safe_policy_warm_started_from_its_unsafe_twin():
  """`warm_start` takes the unsafe twin's actor, reward critics and temperature, keeps
  fresh cost critics and multiplier, and the constrained training then moves the policy
  from the unconstrained optimum 0.8 to the constrained one 0.2."""
  _, unsafe, _ = _train(_config(), calls=20)
  config = _config(cost_limit=LIMIT)
  builder = sac.builder.SACBuilder(config, observation_size=1, action_size=1)
  learner = builder.make_learner(_iterator(builder.iterator_batch_size, seed=1),
                                 jax.random.PRNGKey(3))
  fresh = jax.tree_util.tree_map(np.array, learner.state)
  source = jax.tree_util.tree_map(np.array, unsafe.save())
  learner.warm_start(source)
  state = learner.state
  for name in ('policy_params', 'reward_params', 'reward_target', 'log_alpha', 'policy_opt',
               'reward_opt', 'alpha_opt'):
    for got, want in zip(jax.tree_util.tree_leaves(getattr(state, name)),
                         jax.tree_util.tree_leaves(getattr(source, name))):
      np.testing.assert_array_equal(np.asarray(got), want, err_msg=name)
  for name in ('cost_params', 'cost_target', 'cost_opt', 'lagrange', 'key', 'steps'):
    for got, want in zip(jax.tree_util.tree_leaves(getattr(state, name)),
                         jax.tree_util.tree_leaves(getattr(fresh, name))):
      np.testing.assert_array_equal(np.asarray(got), want, err_msg=name)
  evaluate = jax.jit(builder.make_evaluation_policy())
  (params,) = learner.get_variables(['policy'])
  assert abs(float(evaluate(params, None, jnp.zeros((1, 1)))[0, 0]) - 0.8) < 0.1
  for _ in range(CALLS):
    learner.step()
  (params,) = learner.get_variables(['policy'])
  action = float(evaluate(params, None, jnp.zeros((1, 1)))[0, 0])
  assert abs(action - 0.2) < 0.06 and _cost(action) <= LIMIT + 0.02, action


@pytest.mark.slow
def test_a_cost_penalty_prices_cost_in_the_reward_critics_target():
  """cost_penalty beta (reached at once) trains the reward critics on r - beta c: the same
  update as plain SAC on rewards r - beta c, and for a ramp, beta scaled by steps / ramp."""
  import jax
  import numpy as np
  from cpq_acme import types
  from cpq_acme.agents.sac import config as sac_config
  from cpq_acme.agents.sac import learning as sac_learning
  from cpq_acme.agents.sac import networks as sac_networks
  rng = np.random.default_rng(0)
  n, obs_size, act_size = 64, 3, 2
  batch = types.Transition(
      observation=rng.standard_normal((n, obs_size)).astype(np.float32),
      action=rng.uniform(-1, 1, (n, act_size)).astype(np.float32),
      reward=rng.standard_normal(n).astype(np.float32),
      cost=rng.uniform(0, 1, n).astype(np.float32),
      discount=np.ones(n, np.float32),
      next_observation=rng.standard_normal((n, obs_size)).astype(np.float32))
  nets = sac_networks.make_networks(act_size, hidden=(16, 16))

  def reward_params(config, transitions, steps=0):
    update = sac_learning.make_update_step(nets, config, act_size)
    state = sac_learning.init_state(nets, config, obs_size, act_size, jax.random.PRNGKey(1))
    state = state._replace(steps=state.steps + steps)
    return jax.device_get(update(state, transitions)[0].reward_params)

  plain = sac_config.SACConfig(hidden=(16, 16))
  priced = reward_params(sac_config.SACConfig(hidden=(16, 16), cost_penalty=0.5), batch)
  shifted = reward_params(plain, batch._replace(reward=batch.reward - 0.5 * batch.cost))
  unpriced = reward_params(plain, batch)
  ramp = reward_params(sac_config.SACConfig(hidden=(16, 16), cost_penalty=1.0,
                                            cost_penalty_steps=200), batch, steps=100)
  close = lambda a, b: all(np.allclose(x, y, atol=1e-6) for x, y in zip(
      jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
  assert close(priced, shifted) and close(ramp, shifted)  # Half of 1.0 at half the ramp.
  assert not close(priced, unpriced)


def test_the_committed_unsafe_checkpoints_restore_into_the_learner():
  """The learner checkpoints the safe and frontier behaviours start from
  (`train_behavior.py --init_from rlds_builders/behaviour_policies/v2/<domain>_unsafe`)
  restore, written before the core moved into subpackages, and warm-start today's learner:
  its actor is then the checkpoint's."""
  import os
  import environments
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  for domain in ('hopper', 'cheetah', 'walker'):
    directory = os.path.join(root, 'rlds_builders', 'behaviour_policies', 'v2',
                             f'{domain}_unsafe', 'checkpoints')
    step, state, _ = checkpointing.Checkpointer(directory).restore_latest()
    assert step >= 300_000, (domain, step)
    spec = environments.domain_spec(domain)
    builder = sac.builder.SACBuilder(sac.SACConfig(), spec.observation_size, spec.action_size)
    learner = builder.make_learner(None, jax.random.PRNGKey(0))
    learner.warm_start(state)
    (params,) = learner.get_variables(['policy'])
    source = jax.tree_util.tree_leaves(state.policy_params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(params), source))
