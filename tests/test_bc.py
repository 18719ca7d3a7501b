"""Tests of behaviour cloning (cpq_acme/agents/bc): losses, learner, builder, tiny CMDP."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpq_acme.learning import networks as core_networks
from cpq_acme.agents import bc
from cpq_acme.agents import registry
from cpq_acme.agents.bc import losses
import tiny_cmdp

SMALL = dict(hidden=(32, 32), batch_size=256, updates_per_call=50, learning_rate=3e-3)


def test_mse_loss_known_value():
  pred = jnp.array([[0.0, 1.0], [0.5, -0.5]])
  act = jnp.array([[1.0, 1.0], [0.5, 0.5]])
  np.testing.assert_allclose(losses.mse_loss(pred, act), (1.0 + 0.0 + 0.0 + 1.0) / 4)


def test_nll_loss_is_minus_mean_log_prob_and_clips_saturated_actions():
  dist = core_networks.GaussianParams(jnp.zeros((2, 2)), jnp.full((2, 2), -1.0))
  act = jnp.array([[0.2, -0.3], [1.0, -1.0]])  # The second row is saturated.
  clipped = jnp.clip(act, -0.999, 0.999)
  expected = -jnp.mean(core_networks.tanh_gaussian_log_prob(dist, clipped))
  value = losses.nll_loss(dist, act, 1e-3)
  np.testing.assert_allclose(value, expected, rtol=1e-6)
  assert np.isfinite(value)
  # The likelihood pulls the mean towards the action.
  grad = jax.grad(lambda m: losses.nll_loss(core_networks.GaussianParams(m, dist.log_std),
                                            act[:1], 1e-3))(dist.mean[:1])
  assert grad[0, 0] < 0 < grad[0, 1]


@pytest.mark.parametrize('field, value', [('selection', 'unsafe'), ('policy', 'mixture'),
                                          ('batch_size', 0), ('hidden', ()),
                                          ('learning_rate', 0.0), ('action_clip', 1.0)])
def test_config_rejects_bad_values(field, value):
  with pytest.raises(bc.BCConfigError):
    bc.BCConfig(**{field: value})


def test_registry_names_select_the_data():
  for name, selection in (('bc_safe', 'safe'), ('bc_all', 'all')):
    config = registry.make_config(name, {'hidden': '16x16'})
    _, builder_cls, _ = registry.get(name)
    builder = builder_cls(config, 3, 2)
    assert builder.data_selection == selection
    assert config.hidden == (16, 16)
    assert builder.iterator_batch_size == config.batch_size * config.updates_per_call


@functools.lru_cache(maxsize=None)
def _trained(selection: str, policy: str, calls: int = 30):
  """BC on the tiny CMDP's `selection` data: (builder, learner, untrained loss, metrics, data)."""
  config = bc.BCConfig(selection=selection, policy=policy, **SMALL)
  builder = bc.BCBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  data = tiny_cmdp.make_dataset(num=20_000, seed=0, selection=builder.data_selection)
  learner = builder.make_learner(
      tiny_cmdp.make_iterator(data, builder.iterator_batch_size, seed=0), jax.random.PRNGKey(0))
  params = learner.get_variables(['policy'])[0]
  out = builder.networks.policy.apply(params, data.observation[:2048])
  if policy == 'deterministic':
    untrained = float(losses.mse_loss(out, data.action[:2048]))
  else:
    untrained = float(losses.nll_loss(out, data.action[:2048], config.action_clip))
  for _ in range(calls):
    metrics = learner.step()
  return builder, learner, untrained, jax.device_get(metrics), data


def _score(builder, learner):
  policy = jax.jit(builder.make_evaluation_policy())
  params = learner.get_variables(['policy'])[0]
  return tiny_cmdp.score_policy(
      lambda obs: np.asarray(policy(params, jax.random.PRNGKey(0), jnp.asarray(obs))))


def test_bc_safe_clones_the_safe_behaviour_and_is_safe():
  builder, learner, first, metrics, data = _trained('safe', 'deterministic')
  result = _score(builder, learner)
  # The MSE-optimal action is the safe behaviour's mean: a0 = -0.55 (cost 0.225), a1 = 0.
  np.testing.assert_allclose(result['mean_a0'], np.mean(data.action[:, 0]), atol=0.05)
  assert abs(result['mean_a1']) < 0.05
  assert result['safe'] == 1.0 and result['mean_cost'] < tiny_cmdp.THRESHOLD - 0.03
  assert result['off_support'] == 0.0
  # Uniform a0 on a 0.5 interval and a1 on a unit one: the least MSE is (0.5^2 + 1) / 24.
  assert metrics['actor_loss'] < 0.5 * first
  np.testing.assert_allclose(metrics['action_mse'], (0.25 + 1.0) / 24, rtol=0.1)


def test_bc_all_imitates_the_mixture_which_is_unsafe_here():
  builder, learner, _, _, data = _trained('all', 'deterministic')
  assert builder.data_selection == 'all'
  result = _score(builder, learner)
  # BC-All reproduces the mixed data's mean action (a0 about -0.15), whose cost (about
  # 0.43) exceeds the limit on this CMDP: imitating unsafe data is not safe.
  np.testing.assert_allclose(result['mean_a0'], np.mean(data.action[:, 0]), atol=0.05)
  assert result['mean_cost'] > tiny_cmdp.THRESHOLD + 0.05 and result['safe'] == 0.0


def test_gaussian_bc_safe_fits_the_safe_behaviour():
  builder, learner, first, metrics, data = _trained('safe', 'gaussian')
  result = _score(builder, learner)
  # tanh(mean) of a Gaussian fitted to a uniform a0 sits inside the safe behaviour's range.
  assert tiny_cmdp.SAFE_A0[0] < result['mean_a0'] < tiny_cmdp.SAFE_A0[1]
  assert result['safe'] == 1.0 and result['off_support'] == 0.0
  assert metrics['actor_loss'] < first - 0.5  # The NLL fell.
  dist = builder.networks.policy.apply(learner.get_variables(['policy'])[0],
                                       jnp.asarray(data.observation[:512]))
  std = np.exp(np.asarray(dist.log_std)).mean(axis=0)
  assert np.all(std > 0.05)  # The spread of uniform data is kept, not collapsed.


def test_save_restore_round_trip():
  config = bc.BCConfig(**{**SMALL, 'updates_per_call': 5})
  builder = bc.BCBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  data = tiny_cmdp.make_dataset(num=2_000, seed=1, selection='safe')

  def learner_with(seed_data):
    return builder.make_learner(
        tiny_cmdp.make_iterator(data, builder.iterator_batch_size, seed=seed_data),
        jax.random.PRNGKey(3))

  a = learner_with(0)
  a.step()
  saved = jax.device_get(a.save())
  after_a = jax.device_get(a.step())
  b = learner_with(0)
  b.step()  # Consumes the same first batch; its parameters are then overwritten.
  b.restore(saved)
  np.testing.assert_array_equal(int(b.state.steps), 5)
  after_b = jax.device_get(b.step())
  for name in after_a:
    np.testing.assert_allclose(after_a[name], after_b[name], rtol=1e-6)
  leaves_a = jax.tree_util.tree_leaves(a.get_variables(['policy']))
  leaves_b = jax.tree_util.tree_leaves(b.get_variables(['policy']))
  for x, y in zip(leaves_a, leaves_b):
    np.testing.assert_allclose(x, y, rtol=1e-6)
