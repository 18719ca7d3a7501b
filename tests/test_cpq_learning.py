"""CPQ's learner end to end on the tiny CMDP, and its checkpoint round trip."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpq_acme import learning_utils
from cpq_acme import ood_detector
from cpq_acme.agents import cpq
from cpq_acme.agents.cpq import learning
import tiny_cmdp

# Small networks and fast rates so that the problem is solved in ~1500 updates; every
# algorithmic setting (the detector, the actor, the targets) is the default's.
_TINY = dict(hidden=(64, 64), cvae_hidden=(64, 64), cvae_steps=500, batch_size=128,
             num_sampled_actions=5,
             actor_learning_rate=1e-3, critic_learning_rate=1e-3, updates_per_call=50,
             cost_threshold=tiny_cmdp.THRESHOLD)


def _builder(**overrides):
  config = cpq.CPQConfig(**{**_TINY, **overrides})
  return cpq.CPQBuilder(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)


@functools.lru_cache(maxsize=None)
def _trained(num_updates: int = 1500):
  builder = _builder()
  iterator = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(20_000, seed=0),
                                     builder.iterator_batch_size, seed=0)
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  history = [learner.step() for _ in range(num_updates // builder.config.updates_per_call)]
  return builder, learner, jax.device_get(history)


@pytest.mark.slow
def test_cpq_finds_the_safe_optimum_inside_the_support():
  builder, learner, _ = _trained()
  policy = jax.jit(builder.make_evaluation_policy())
  params = learner.get_variables(['policy'])[0]
  score = tiny_cmdp.score_policy(lambda obs: policy(params, None, obs))
  assert score['off_support'] == 0.0, score          # The rare high-reward actions avoided.
  # The unsafe region too, up to the critic's error at the boundary (the actor finds the
  # states where Q_c underestimates the cost: 0.30 to 0.34 over seeds).
  assert score['mean_cost'] <= tiny_cmdp.THRESHOLD + 0.05, score
  # Better than the safe behaviour (0.45), short of the optimum's 0.725 by at most 0.15: CPQ
  # is conservative along a1, as the raised OOD cost values spill over to the support's edge.
  assert score['mean_reward'] >= tiny_cmdp.SAFE_OPTIMUM_REWARD - 0.15, score
  assert abs(score['mean_a0'] - tiny_cmdp.SAFE_OPTIMUM[0]) < 0.1, score


def test_metrics_are_finite_and_phases_switch():
  builder, learner, history = _trained()
  assert set(history[0]) == set(learning.METRICS)
  assert all(learning_utils.all_finite(m) for m in history)
  phases = [float(m['phase']) for m in history]
  cvae_calls = learner.cvae_updates // builder.config.updates_per_call
  assert phases == [0.0] * cvae_calls + [1.0] * (len(history) - cvae_calls)
  policy_phase = history[cvae_calls:]
  # The OOD test flagged some sampled actions, and d was measured during pre-training.
  assert max(float(m['ood_fraction']) for m in policy_phase) > 0.0
  assert float(history[-1]['ood_kl_threshold']) > 0.0
  assert float(history[-1]['cvae_loss']) == float(history[cvae_calls - 1]['cvae_loss'])


def test_save_restore_round_trip_continues_identically():
  builder = _builder(hidden=(16, 16), cvae_hidden=(16, 16), cvae_steps=20, updates_per_call=10,
                     num_sampled_actions=3)
  batches = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(2_000, seed=1),
                                    builder.iterator_batch_size, seed=1)
  fixed = [next(batches) for _ in range(5)]
  # One learner replays batches 2-4 after its restore (a second learner would compile again).
  learner = builder.make_learner(iter(fixed + fixed[2:]), jax.random.PRNGKey(3))
  for _ in range(2):  # 20 updates: the CVAE phase (cvae_steps 20) is done.
    learner.step()
  saved = jax.device_get(learner.save())
  expected = [jax.device_get(learner.step()) for _ in range(3)]  # The policy phase.
  final = jax.device_get(learner.get_variables(['policy'])[0])
  fresh = builder.make_learner(iter([]), jax.random.PRNGKey(99))
  assert fresh.current_update is fresh._cvae_update
  fresh.restore(saved)  # A fresh learner takes the whole state, phase included.
  assert fresh.current_update is fresh._policy_update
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


def test_learner_refuses_a_missing_cost_threshold():
  with pytest.raises(cpq.CPQConfigError, match='cost_threshold is None'):
    _builder(cost_threshold=None).make_learner(iter([]), jax.random.PRNGKey(0))


def test_gaussian_cvae_and_elbo_score_run_through_both_phases():
  builder = _builder(cvae_likelihood='gaussian', cvae_decoder_std=0.1, ood_score='elbo',
                     cvae_steps=100)
  iterator = tiny_cmdp.make_iterator(tiny_cmdp.make_dataset(2_000, seed=0),
                                     builder.iterator_batch_size, seed=0)
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  history = jax.device_get([learner.step() for _ in range(4)])
  assert [float(m['phase']) for m in history] == [0.0, 0.0, 1.0, 1.0]
  assert all(learning_utils.all_finite(m) for m in history)
  assert float(history[-1]['ood_kl_threshold']) > 0.0  # d measured on the ELBO score.


def test_unknown_ood_score_is_a_config_error():
  with pytest.raises(cpq.CPQConfigError, match='ood_score'):
    cpq.CPQConfig(ood_score='density')


def _gated_learner(gate, **overrides):
  builder = _builder(cvae_steps=100, detector_gate=gate, **overrides)
  data = tiny_cmdp.make_dataset(4_000, seed=0)
  from cpq_acme import data as data_lib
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
  assert float(history[-1]['phase']) == 1.0
  report = learner.detector_report
  assert report is not None and 0.0 <= report.uniform_flagged <= 1.0
  assert 0.0 < report.data_flagged < 1.0, report
