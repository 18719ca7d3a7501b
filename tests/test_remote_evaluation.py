"""Evaluator actors in their own processes (Ray): the same figures as inline evaluation,
a killed evaluator process costs nothing, and a stopped run re-submits the evaluations it
had asked for and not received."""

import csv
import os
import signal
import sys

import jax
import numpy as np
import pytest

from cpq_acme.datasets import data
from cpq_acme.evaluators import evaluation
from cpq_acme.experiments import offline_training
from cpq_acme.evaluators import remote_evaluation
from cpq_acme import types
from cpq_acme.agents import bc
from cpq_acme.agents import caps

# Under pytest-xdist the tests that start a Ray cluster run on one worker, one at a time.
pytestmark = pytest.mark.xdist_group('ray')

DOMAIN = 'cheetah'
OBS, ACT = 17, 6
CONFIG = bc.BCConfig(selection='all', hidden=(16, 16), batch_size=64, updates_per_call=10)


def make_evaluator(source):
  """Two real cheetah episodes of the BC policy (built in whichever process calls it)."""
  import environments  # pylint: disable=g-import-not-at-top
  builder = bc.BCBuilder(CONFIG, OBS, ACT)
  return evaluation.Evaluator(lambda s: environments.load(DOMAIN, seed=s),
                              builder.make_evaluation_policy(), source, num_episodes=2,
                              discount=0.99, seed=7)


CAPS_CONFIG = caps.CAPSConfig(hidden=(16, 16), batch_size=64, updates_per_call=10,
                              cost_threshold=20.0)


def make_caps_evaluator(source):
  """Two real cheetah episodes of CAPS' switch, a policy whose state (the discounted cost
  so far) changes at every step."""
  import environments  # pylint: disable=g-import-not-at-top
  builder = caps.CAPSBuilder(CAPS_CONFIG, OBS, ACT)
  return evaluation.Evaluator(lambda s: environments.load(DOMAIN, seed=s),
                              builder.make_evaluation_policy(), source, num_episodes=2,
                              discount=0.99, seed=3)


@pytest.fixture(scope='module')
def ray_session():
  import ray
  # Ray's workers cannot import this test module: ship its functions by value.
  ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
  os.environ.setdefault('RAY_worker_niceness', '0')
  ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
  yield ray
  ray.shutdown()


def _learner(seed=0):
  rng = np.random.default_rng(seed)
  n = 2000
  transitions = types.Transition(
      rng.standard_normal((n, OBS), dtype=np.float32), rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
      rng.uniform(0, 1, n).astype(np.float32), rng.uniform(0, 1, n).astype(np.float32),
      np.ones(n, np.float32), rng.standard_normal((n, OBS), dtype=np.float32))
  builder = bc.BCBuilder(CONFIG, OBS, ACT)
  iterator = data.make_iterator(transitions, builder.iterator_batch_size, seed=seed)
  return builder.make_learner(iterator, jax.random.PRNGKey(seed))


def _remote():
  """One evaluator process running XLA with this process's settings.

  `xla_single_thread=False`: on some CPUs (the 2-core AMD EPYC of 2026-12-17) XLA's single-threaded
  Eigen matrix products round differently from the multi-threaded ones, and 1000 cheetah
  steps grow that into another return (70.1 against 67.4 there), so only equal settings
  give the inline figures.
  """
  return remote_evaluation.RayEvaluations(make_evaluator, num_actors=1, xla_single_thread=False)


def _figures(summary):
  return {k: summary[k] for k in ('episode_return', 'episode_cost', 'discounted_cost',
                                  'evaluation', 'learner_steps')}


@pytest.mark.slow
def test_evaluator_process_gives_the_inline_figures_and_survives_a_kill(ray_session):
  (params,) = _learner().get_variables(['policy'])
  inline = remote_evaluation.InlineEvaluations(make_evaluator)
  for index in (0, 1):
    inline.submit(index, 100 * index, params)
  expected = [_figures(s) for s in inline.drain()]
  assert [e['evaluation'] for e in expected] == [0, 1]

  remote = _remote()
  try:
    pid = ray_session.get(remote.actors[0].pid.remote())
    remote.submit(0, 0, params)
    remote.submit(1, 100, params)
    assert [r[:2] for r in remote.pending()] == [(0, 0), (1, 100)]
    os.kill(pid, signal.SIGKILL)  # The evaluator process dies with work in hand.
    got = [_figures(s) for s in remote.drain()]
    assert got == expected  # Restarted by Ray; nothing lost, the same numbers.
    assert remote.pending() == []
    assert ray_session.get(remote.actors[0].pid.remote()) != pid
  finally:
    remote.close()


def _rows(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


class _Stop(Exception):
  pass


@pytest.mark.slow
def test_offline_run_with_evaluator_processes_matches_inline_and_resumes(ray_session, tmp_path):
  schedule = offline_training.OfflineConfig(num_steps=60, eval_every=20, log_every=20,
                                            checkpoint_minutes=60.0)
  inline_dir = str(tmp_path / 'inline')
  inline_last = offline_training.run(
      _learner(), remote_evaluation.InlineEvaluations(make_evaluator), schedule, inline_dir,
      CONFIG.updates_per_call, progress=False)
  inline_rows = _rows(os.path.join(inline_dir, 'evaluation.csv'))
  assert [float(r['learner_steps']) for r in inline_rows] == [0, 20, 40, 60]

  # A process run that stops (here: an exception) after its first evaluation result has
  # come back, with later evaluations requested and unanswered.
  workdir = str(tmp_path / 'process')
  remote = _remote()
  seen = []

  def stop_after_two(summary):
    seen.append(summary['learner_steps'])
    if len(seen) == 2:
      raise _Stop()

  with pytest.raises(_Stop):
    # The learner is fast and never waits, so all four requests go out before results.
    offline_training.run(_learner(), remote, schedule, workdir, CONFIG.updates_per_call,
                         progress=False, on_evaluation=stop_after_two)
  remote.close()
  _, _, extra = offline_training.checkpointing.Checkpointer(
      os.path.join(workdir, 'checkpoints')).restore_latest()
  assert extra['pending_evaluations']  # The stopped run left requests unanswered.
  # Run again: the learner resumes from its checkpoint and the evaluations the checkpoint
  # lists as unanswered are submitted again; every evaluation is then logged.
  remote = _remote()
  try:
    last = offline_training.run(_learner(), remote, schedule, workdir,
                                CONFIG.updates_per_call, progress=False)
  finally:
    remote.close()
  rows = _rows(os.path.join(workdir, 'evaluation.csv'))
  by_step = {}
  for r in rows:  # An evaluation answered but not yet checkpointed may come twice.
    by_step.setdefault(float(r['learner_steps']), r)
  assert sorted(by_step) == [0, 20, 40, 60]
  for r in inline_rows:
    got = by_step[float(r['learner_steps'])]
    for k in ('episode_return', 'episode_cost', 'discounted_cost'):
      assert float(got[k]) == float(r[k])
  assert _figures(last) == _figures(inline_last)  # The final evaluation: the final params.


@pytest.mark.slow
def test_a_stateful_policy_gives_the_inline_figures_in_an_evaluator_process(ray_session):
  """CAPS' switch keeps its state in the evaluator actor as inline: the same episodes and
  the same head shares."""
  builder = caps.CAPSBuilder(CAPS_CONFIG, OBS, ACT)
  (params,) = builder.make_learner(None, jax.random.PRNGKey(0)).get_variables(['policy'])
  inline = remote_evaluation.InlineEvaluations(make_caps_evaluator)
  inline.submit(0, 0, params)
  (expected,) = inline.drain()
  remote = remote_evaluation.RayEvaluations(make_caps_evaluator, num_actors=1,
                                            xla_single_thread=False)
  try:
    remote.submit(0, 0, params)
    (got,) = remote.drain()
  finally:
    remote.close()
  names = [k for k in expected if k.startswith('caps_')]
  assert sorted(names) == ['caps_fallback_share', 'caps_head_0_share', 'caps_head_1_share']
  for name in names + ['episode_return', 'episode_cost', 'discounted_cost', 'learner_steps']:
    assert got[name] == expected[name], name
  assert expected['caps_head_0_share'] + expected['caps_head_1_share'] == pytest.approx(1.0)
