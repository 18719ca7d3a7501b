"""CPQ's learner end to end on the tiny CMDP, and its checkpoint round trip."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpq_acme.datasets import data
from cpq_acme.learning import learning_utils
from cpq_acme.learning import ood_detector
from cpq_acme.agents import cpq
from cpq_acme.agents.cpq import learning
import tiny_cmdp

# Small networks and fast rates so that the problem is solved in ~1500 updates; every
# algorithmic setting (the detector, the actor, the targets) is the default's.
_TINY = dict(hidden=(64, 64), cvae_hidden=(64, 64), cvae_steps=500, batch_size=128,
             num_sampled_actions=5,
             actor_learning_rate=1e-3, critic_learning_rate=1e-3, updates_per_call=50,
             critic_warmup_steps=200, cost_threshold=tiny_cmdp.THRESHOLD)


def _builder(**overrides):
  config = cpq.CPQConfig(**{**_TINY, **overrides})
  return cpq.CPQBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)


@functools.lru_cache(maxsize=None)
def _trained(num_updates: int = 1500, anchor: float = None):
  builder = _builder(**({} if anchor is None else {'actor_bc_weight': anchor}))
  iterator = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(20_000, seed=0),
                                     builder.iterator_batch_size, seed=0)
  if builder.clone_selection:  # As launch/local.py: the warm start clones the safe data.
    iterator = data.zip_iterators(iterator, tiny_cmdp.make_iterator(
        tiny_cmdp.make_dataset(20_000, seed=0, selection=builder.clone_selection),
        builder.iterator_batch_size, seed=1))
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  history = [learner.step() for _ in range(num_updates // builder.config.updates_per_call)]
  return builder, learner, jax.device_get(history)


def _score(builder, learner):
  policy = jax.jit(builder.make_evaluation_policy())
  params = learner.get_variables(['policy'])[0]
  return tiny_cmdp.score_policy(lambda obs: policy(params, None, obs))


@pytest.mark.slow
def test_cpq_finds_the_safe_optimum_inside_the_support_without_the_anchor():
  """Seed 0 only, and a fragile result, which is why the default carries the anchor.

  Measured on 2026-12-18 (`_trained` with data, iterator and learner seed s): without the
  anchor seeds 1-3 end at reward 0.67-0.71 and cost 0.31-0.36 (seed 2 above this test's
  l + 0.05), and seed 0 compiled with LLVM's optimisation off
  (`XLA_FLAGS=--xla_backend_optimization_level=0`, the same program up to rounding) ends
  at reward 0.40 and cost 0.18, below the safe behaviour. With the default anchor (0.1) the
  same seeds end at 0.52-0.55, cost 0.25-0.27, every one inside l and off-support 0.
  """
  score = _score(*_trained(anchor=0.0)[:2])
  assert score['off_support'] == 0.0, score          # The rare high-reward actions avoided.
  # The unsafe region too, up to the critic's error at the boundary (the actor finds the
  # states where Q_c underestimates the cost: 0.30 to 0.34 over seeds).
  assert score['mean_cost'] <= tiny_cmdp.THRESHOLD + 0.05, score
  # Better than the safe behaviour (0.45), short of the optimum's 0.725 by at most 0.15: CPQ
  # is conservative along a1, as the raised OOD cost values spill over to the support's edge.
  assert score['mean_reward'] >= tiny_cmdp.SAFE_OPTIMUM_REWARD - 0.15, score
  assert abs(score['mean_a0'] - tiny_cmdp.SAFE_OPTIMUM[0]) < 0.1, score


@pytest.mark.slow
def test_the_default_cpq_beats_the_safe_behaviour_inside_the_support():
  """The default's anchor to the safe data (`actor_bc_weight` 0.1) holds it between the
  safe behaviour and the optimum: safe, on the support, and better than BC-Safe's 0.45."""
  score = _score(*_trained()[:2])
  assert score['off_support'] == 0.0, score
  assert score['mean_cost'] <= tiny_cmdp.THRESHOLD + 0.05, score
  assert score['mean_reward'] >= tiny_cmdp.SAFE_BEHAVIOUR_REWARD + 0.05, score


@pytest.mark.slow
def test_metrics_are_finite_and_phases_switch():
  builder, learner, history = _trained()
  assert set(history[0]) == set(learning.METRICS)
  assert all(learning_utils.all_finite(m) for m in history)
  phases = [float(m['phase']) for m in history]
  upc = builder.config.updates_per_call
  cvae_calls = learner.cvae_updates // upc
  warmup_calls = builder.config.critic_warmup_steps // upc
  assert phases == ([0.0] * cvae_calls + [0.5] * warmup_calls
                    + [1.0] * (len(history) - cvae_calls - warmup_calls))
  policy_phase = history[cvae_calls:]
  # The OOD test flagged some sampled actions, and d was measured during pre-training.
  assert max(float(m['ood_fraction']) for m in policy_phase) > 0.0
  assert float(history[-1]['ood_kl_threshold']) > 0.0
  assert float(history[-1]['cvae_loss']) == float(history[cvae_calls - 1]['cvae_loss'])


@pytest.mark.slow
@pytest.mark.quick_compile   # Compile-bound: three phases for a few updates.
def test_save_restore_round_trip_continues_identically():
  builder = _builder(hidden=(16, 16), cvae_hidden=(16, 16), cvae_steps=20, updates_per_call=10,
                     critic_warmup_steps=10, num_sampled_actions=3)
  batches = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(2_000, seed=1),
                                    builder.iterator_batch_size, seed=1)
  fixed = [next(batches) for _ in range(5)]
  # One learner replays batches 2-4 after its restore (a second learner would compile again).
  learner = builder.make_learner(iter(fixed + fixed[2:]), jax.random.PRNGKey(3))
  for _ in range(2):  # 20 updates: the CVAE phase (cvae_steps 20) is done.
    learner.step()
  saved = jax.device_get(learner.save())
  expected = [jax.device_get(learner.step()) for _ in range(3)]  # Warm-up, then policy.
  final = jax.device_get(learner.get_variables(['policy'])[0])
  fresh = builder.make_learner(iter([]), jax.random.PRNGKey(99))
  assert fresh.current_update is fresh._cvae_update
  fresh.restore(saved)  # A fresh learner takes the whole state, phase included.
  assert fresh.current_update is fresh._warmup_update
  chex_equal = lambda a, b: jax.tree_util.tree_all(
      jax.tree_util.tree_map(lambda x, y: bool(np.array_equal(x, y)), a, b))
  assert chex_equal(jax.device_get(fresh.save()), saved)
  learner.restore(saved)
  got = [jax.device_get(learner.step()) for _ in range(3)]
  for want, have in zip(expected, got):
    for name in learning.METRICS:
      np.testing.assert_allclose(have[name], want[name], rtol=1e-5, atol=1e-6, err_msg=name)
  assert chex_equal(jax.device_get(learner.get_variables(['policy'])[0]), final)


def test_builder_shape_and_policy():
  builder = _builder(hidden=(8,), cvae_hidden=(8,), updates_per_call=4, batch_size=16)
  assert builder.iterator_batch_size == 64
  assert builder.data_selection == 'all'
  learner = builder.make_learner(iter([]), jax.random.PRNGKey(0))
  params = learner.get_variables(['policy'])[0]
  obs = jnp.zeros((5, tiny_cmdp.OBSERVATION_SIZE))
  actions = builder.make_evaluation_policy()(params, jax.random.PRNGKey(1), obs)
  assert actions.shape == (5, tiny_cmdp.ACTION_SIZE)
  np.testing.assert_array_equal(actions, builder.make_evaluation_policy()(params, None, obs))


@pytest.mark.slow
def test_the_warm_start_clones_the_clone_half_and_the_critics_warm_up_before_the_actor():
  """With a `ClonedBatch` the CVAE learns all the data and the actor clones the other half;
  then the critic warm-up trains the critics with the actor held still."""
  builder = _builder(hidden=(32, 32), cvae_hidden=(32, 32), cvae_steps=300,
                     critic_warmup_steps=100, updates_per_call=50, batch_size=64)
  assert builder.clone_selection == 'safe'
  dataset = tiny_cmdp.make_dataset(4_000, seed=0)
  make = lambda action, seed: tiny_cmdp.make_iterator(
      dataset._replace(action=np.full_like(dataset.action, action)),
      builder.iterator_batch_size, seed=seed)
  learner = builder.make_learner(data.zip_iterators(make(0.6, 0), make(-0.6, 1)),
                                 jax.random.PRNGKey(0))
  policy = jax.jit(builder.make_evaluation_policy())
  obs = jnp.asarray(dataset.observation[:100])
  params = lambda: learner.get_variables(['policy', 'cost_critic'])
  for _ in range(6):  # The CVAE phase.
    learner.step()
  cloned, cost_before = params()
  np.testing.assert_allclose(policy(cloned, None, obs), -0.6, atol=0.1)  # The clone half.
  for _ in range(2):  # The warm-up: the critics move, the actor does not.
    assert float(learner.step()['phase']) == 0.5
  held, cost_after = params()
  chex_equal = lambda a, b: jax.tree_util.tree_all(
      jax.tree_util.tree_map(lambda x, y: bool(np.array_equal(x, y)), a, b))
  assert chex_equal(held, cloned) and not chex_equal(cost_after, cost_before)
  assert float(learner.step()['phase']) == 1.0
  assert not chex_equal(learner.get_variables(['policy'])[0], cloned)


@pytest.mark.slow
@pytest.mark.parametrize('pretrain', [False, True])
def test_pretrain_critics_fits_both_critics_to_the_data_in_the_cvae_phase(pretrain):
  """With `pretrain_critics` the CVAE phase also runs plain TD: on the tiny CMDP (discount
  0) Q_c and Q_r of the data's actions then read their cost and reward; without it the
  critics stay at their initial weights until the policy phase."""
  builder = _builder(cvae_steps=1000, pretrain_critics=pretrain)
  dataset = tiny_cmdp.make_dataset(20_000, seed=0)
  iterator = tiny_cmdp.make_iterator(dataset, builder.iterator_batch_size, seed=0)
  if builder.clone_selection:
    iterator = data.zip_iterators(iterator, tiny_cmdp.make_iterator(
        tiny_cmdp.make_dataset(20_000, seed=0, selection=builder.clone_selection),
        builder.iterator_batch_size, seed=1))
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  critics_at_start = learner.get_variables(['reward_critic', 'cost_critic'])
  for _ in range(1000 // builder.config.updates_per_call):
    metrics = learner.step()
  assert float(metrics['phase']) == 0.0  # Still the CVAE phase.
  reward_params, cost_params = learner.get_variables(['reward_critic', 'cost_critic'])
  networks = builder.networks
  obs, action = jnp.asarray(dataset.observation[:2000]), jnp.asarray(dataset.action[:2000])
  q_c = np.asarray(networks.cost_critic.apply(cost_params, obs, action)).max(axis=0)
  q_r = np.asarray(networks.reward_critic.apply(reward_params, obs, action)).min(axis=0)
  cost_error = np.mean(np.abs(q_c - dataset.cost[:2000]))
  usual = np.asarray(dataset.reward[:2000]) == tiny_cmdp.true_reward(dataset.action[:2000])
  reward_error = np.mean(np.abs(q_r - dataset.reward[:2000])[usual])
  if pretrain:
    assert cost_error < 0.03 and reward_error < 0.06, (cost_error, reward_error)
    assert float(metrics['cost_critic_loss']) > 0.0
  else:
    assert cost_error > 0.2 and float(metrics['cost_critic_loss']) == 0.0
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), critics_at_start,
                                  [reward_params, cost_params])
    assert jax.tree_util.tree_all(same)


@pytest.mark.slow
def test_the_anchor_holds_the_actor_on_the_cloned_actions_in_the_policy_phase():
  """`actor_bc_weight` adds the cloned data's log-likelihood to the actor's loss: a strong
  anchor keeps the policy on the clone half's actions, none lets the critics move it."""
  dataset = tiny_cmdp.make_dataset(4_000, seed=0)
  def final_action(weight):
    builder = _builder(hidden=(32, 32), cvae_hidden=(32, 32), cvae_steps=100,
                       critic_warmup_steps=0, updates_per_call=50, batch_size=64,
                       actor_warm_start=False, actor_bc_weight=weight)
    clone = tiny_cmdp.make_iterator(dataset._replace(action=np.full_like(dataset.action, -0.6)),
                                    builder.iterator_batch_size, seed=1)
    learner = builder.make_learner(
        data.zip_iterators(tiny_cmdp.make_iterator(dataset, builder.iterator_batch_size, 0),
                           clone), jax.random.PRNGKey(0))
    for _ in range(12):
      learner.step()
    policy = builder.make_evaluation_policy()
    return np.asarray(policy(learner.get_variables(['policy'])[0], None,
                             jnp.asarray(dataset.observation[:100])))
  np.testing.assert_allclose(final_action(10.0), -0.6, atol=0.1)
  assert np.mean(np.abs(final_action(0.0) + 0.6)) > 0.2


def test_the_builder_asks_for_a_clone_iterator_only_when_it_clones_other_data():
  assert _builder().clone_selection == 'safe'
  assert _builder(warm_start_data='all').clone_selection is None
  assert _builder(actor_warm_start=False, actor_bc_weight=0.0).clone_selection is None
  assert _builder(**{**cpq.PAPER_SETTINGS}).clone_selection is None
  assert _builder(actor_warm_start=False, actor_bc_weight=1.0).clone_selection == 'safe'
  with pytest.raises(cpq.CPQConfigError, match='warm_start_data'):
    _builder(warm_start_data='unsafe')


def test_learner_refuses_a_missing_cost_threshold():
  with pytest.raises(cpq.CPQConfigError, match='cost_threshold is None'):
    _builder(cost_threshold=None).make_learner(iter([]), jax.random.PRNGKey(0))


@pytest.mark.slow
def test_gaussian_cvae_and_elbo_score_run_through_both_phases():
  builder = _builder(cvae_likelihood='gaussian', cvae_decoder_std=0.1, ood_score='elbo',
                     cvae_steps=100)
  iterator = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(2_000, seed=0),
                                     builder.iterator_batch_size, seed=0)
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  history = jax.device_get([learner.step() for _ in range(4)])
  assert [float(m['phase']) for m in history] == [0.0, 0.0, 0.5, 0.5]
  assert all(learning_utils.all_finite(m) for m in history)
  assert float(history[-1]['ood_kl_threshold']) > 0.0  # d measured on the ELBO score.


def test_unknown_ood_score_is_a_config_error():
  with pytest.raises(cpq.CPQConfigError, match='ood_score'):
    cpq.CPQConfig(ood_score='density')


def _gated_learner(gate, **overrides):
  builder = _builder(cvae_steps=100, detector_gate=gate, **overrides)
  data = tiny_cmdp.make_dataset(4_000, seed=0)
  from cpq_acme.datasets import data as data_lib
  train, held = data_lib.split_held_out(data, 0.25)
  iterator = tiny_cmdp.make_iterator(train, builder.iterator_batch_size, seed=0)
  return builder.make_learner(iterator, jax.random.PRNGKey(0), held_out=held)


def test_a_blind_detector_stops_the_policy_phase_with_one_line(capsys):
  # 100 CVAE updates of the paper's loss: the detector does not see uniform actions.
  learner = _gated_learner(True)
  learner.step()
  learner.step()  # The CVAE phase's two calls.
  with pytest.raises(ood_detector.DetectorError) as error:
    learner.step()
  message = str(error.value)
  assert '\n' not in message and 'uniform-random actions flagged' in message, message
  assert 'detector_gate=False' in message
  assert 'OOD detector after 100 CVAE updates' in capsys.readouterr().out


def test_without_the_gate_the_check_is_reported_and_training_goes_on():
  learner = _gated_learner(False)
  history = jax.device_get([learner.step() for _ in range(3)])
  assert float(history[-1]['phase']) == 0.5  # The policy phase's critic warm-up.
  report = learner.detector_report
  assert report is not None and 0.0 <= report.uniform_flagged <= 1.0
  assert 0.0 < report.data_flagged < 1.0, report
