"""Seeds as a batch axis: a seed trained in a group equals the same seed trained alone."""

import dataclasses
import os

import jax
import numpy as np
import pytest

import environments
from cpq_acme.utils import checkpointing
from cpq_acme.datasets import data
from cpq_acme.evaluators import evaluation
from cpq_acme.experiments import offline_training
from cpq_acme.evaluators import remote_evaluation
from cpq_acme.learning import seed_group
from cpq_acme.agents import registry

import helpers
import tiny_cmdp

# Compile-bound: tiny learners for a few updates, grouped and alone (tests/conftest.py).
pytestmark = pytest.mark.quick_compile

# Each agent's smallest configuration, with a schedule that crosses its phases in 40
# updates (CPQ's CVAE phase ends at 10; CBPL plays two rounds of 10 + 5 and is done at 40).
_TINY = {
    'cpq': {'hidden': '32x32', 'cvae_hidden': '32x32', 'cvae_steps': '10'},
    'bc_safe': {'hidden': '32x32'},
    'bc_all': {'hidden': '32x32'},
    'bcq_lag': {'actor_hidden': '32x32', 'critic_hidden': '32x32', 'cvae_hidden': '32x32'},
    'bear_lag': {'hidden': '32x32', 'cvae_hidden': '32x32', 'warmup_steps': '10'},
    'cbpl': {'actor_hidden': '32x32', 'critic_hidden': '32x32', 'cvae_hidden': '32x32',
             'fqe_hidden': '32x32', 'cvae_steps': '10', 'num_rounds': '2',
             'best_response_steps': '10', 'fqe_steps': '5'},
}
_CALLS = 10  # 50 updates: CBPL's last two calls are after its schedule (no training).
_SEEDS = (0, 1)


def _builder(agent):
  config_cls, builder_cls, _ = registry.get(agent)
  fixed = ({'cost_threshold': 0.3}
           if 'cost_threshold' in {f.name for f in dataclasses.fields(config_cls)} else {})
  config = registry.make_config(agent, {**_TINY[agent], 'batch_size': '32',
                                        'updates_per_call': '5'}, **fixed)
  return builder_cls(config, tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)


_DATA = tiny_cmdp.make_dataset(4_000, seed=0)


def _group(builder, seeds, num_threads=1):
  iterator = data.make_group_iterator(_DATA, builder.iterator_batch_size, seeds)
  return seed_group.SeedGroup(
      [builder.make_learner(None, jax.random.PRNGKey(s)) for s in seeds], iterator,
      num_threads=num_threads)


def _assert_trees_close(a, b, what):
  leaves_a, tree_a = jax.tree_util.tree_flatten(jax.device_get(a))
  leaves_b, tree_b = jax.tree_util.tree_flatten(jax.device_get(b))
  assert tree_a == tree_b, what
  for x, y in zip(leaves_a, leaves_b):
    np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64),
                               rtol=2e-4, atol=2e-5, err_msg=what)


def test_group_iterator_rows_are_the_single_seed_batches():
  group = data.make_group_iterator(_DATA, 16, [3, 7])
  singles = [data.make_iterator(_DATA, 16, seed=s) for s in (3, 7)]
  for _ in range(3):
    batch = next(group)
    assert batch.observation.shape == (2, 16, tiny_cmdp.OBSERVATION_SIZE)
    for row, single in enumerate(singles):
      expected = next(single)
      for x, y in zip(batch, expected):
        np.testing.assert_array_equal(x[row], y)


# BC-Safe (the quickest) in the fast lane; the others, CBPL with its round ends and idle
# end among them, in the full suite. CPQ's group is checked through the launcher instead
# (test_local_smoke's seed group: seed 0 of a group against its smoke run alone), which
# costs one program rather than two more compilations of its three phases here.
@pytest.mark.parametrize('agent', [a if a == 'bc_safe' else pytest.param(a, marks=pytest.mark.slow)
                                   for a in sorted(_TINY) if a != 'cpq'])
def test_a_seed_in_a_group_trains_as_it_does_alone(agent):
  builder = _builder(agent)
  group = _group(builder, _SEEDS)
  for _ in range(_CALLS):
    metrics = group.step()
  assert all(np.shape(m)[0] == len(_SEEDS) for m in jax.tree_util.tree_leaves(metrics))
  # The last seed alone (its row of the group is not the first, so nothing lines up by
  # accident); compiling a single learner per seed would double the test's time.
  for i, seed in list(enumerate(_SEEDS))[-1:]:
    alone = builder.make_learner(data.make_iterator(_DATA, builder.iterator_batch_size, seed),
                                 jax.random.PRNGKey(seed))
    for _ in range(_CALLS):
      single_metrics = alone.step()
    member = group.member(i)
    _assert_trees_close(member.save(), alone.save(), f'{agent} seed {seed}: training state')
    _assert_trees_close(member.get_variables(['policy']), alone.get_variables(['policy']),
                        f'{agent} seed {seed}: policy')
    _assert_trees_close(seed_group.tree_slice(metrics, i), single_metrics,
                        f'{agent} seed {seed}: metrics')
  # The seeds differ from each other (each has its own keys and batches).
  a, b = (jax.tree_util.tree_leaves(group.member(i).save())[0] for i in (0, 1))
  assert not np.allclose(a, b)


@pytest.mark.slow
def test_a_group_split_over_threads_trains_as_one_part():
  """Three seeds in two threads' parts (2 + 1), then two (1 + 1)."""
  builder = _builder('bc_safe')
  one, split = _group(builder, (0, 1, 2)), _group(builder, (0, 1, 2), num_threads=2)
  for _ in range(4):
    metrics_one, metrics_split = one.step(), split.step()
  _assert_trees_close(metrics_split, metrics_one, 'metrics')
  for i in range(3):
    _assert_trees_close(split.member(i).save(), one.member(i).save(), f'seed {i}')
  split.remove(0)  # Two left: one in each thread.
  one.remove(0)
  _assert_trees_close(split.step(), one.step(), 'metrics after a seed left')


@pytest.mark.slow
def test_cbpl_with_an_early_stop_refuses_a_group():
  builder = _builder('cbpl')
  builder = type(builder)(dataclasses.replace(builder.config, gap_tolerance=0.1),
                          tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  with pytest.raises(seed_group.LockstepError, match='gap_tolerance'):
    _group(builder, (0, 1))


class _PoisonRow:
  """NaN observations in one row of a group iterator after `after` batches."""

  def __init__(self, iterator, row, after):
    self._iterator, self._row, self._after, self._count = iterator, row, after, 0

  def __iter__(self):
    return self

  def __next__(self):
    batch = next(self._iterator)
    self._count += 1
    if self._count > self._after:
      observation = batch.observation.copy()
      observation[self._row] = np.nan
      batch = batch._replace(observation=observation)
    return batch


def _run_group(builder, seeds, workdirs, steps, poison=None, keep=False):
  start = min(offline_training.resume_step(w) for w in workdirs)
  iterator = data.make_group_iterator(_DATA, builder.iterator_batch_size, seeds,
                                      start=start // builder.config.updates_per_call)
  if poison is not None:
    iterator = _PoisonRow(iterator, *poison)
  group = seed_group.SeedGroup(
      [builder.make_learner(None, jax.random.PRNGKey(s)) for s in seeds], iterator)

  def make_evaluator(source):
    return evaluation.Evaluator(
        lambda s: helpers.TimeLimit(environments.load('cheetah', seed=s), 5),
        lambda params, key, obs: np.zeros((obs.shape[0], 6), np.float32), source,
        num_episodes=1, seed=3)

  schedule = offline_training.OfflineConfig(num_steps=steps, eval_every=20, log_every=10,
                                            keep_evaluation_checkpoints=keep)
  return offline_training.run_group(
      group, [remote_evaluation.InlineEvaluations(make_evaluator) for _ in seeds], schedule,
      workdirs, builder.config.updates_per_call, progress=False)


def test_a_nan_stops_its_seed_and_the_others_finish(tmp_path):
  builder = _builder('bc_safe')
  workdirs = [str(tmp_path / f'seed_{s}') for s in (0, 1)]
  outcomes = _run_group(builder, (0, 1), workdirs, steps=40, poison=(1, 3))
  assert outcomes[0].error is None and outcomes[0].summary['learner_steps'] == 40
  assert isinstance(outcomes[1].error, offline_training.NonFiniteLossError)
  assert 'at learner step 20' in str(outcomes[1].error)
  with open(os.path.join(workdirs[0], 'learner.csv')) as f:
    assert len(f.read().strip().splitlines()) == 1 + 4  # Header and steps 10 to 40.


@pytest.mark.slow
def test_group_runs_resume_per_seed_and_finished_seeds_are_not_retrained(tmp_path):
  builder = _builder('bc_safe')
  workdirs = [str(tmp_path / f'seed_{s}') for s in (0, 1)]
  first = _run_group(builder, (0, 1), workdirs, steps=20)
  assert [o.summary['learner_steps'] for o in first] == [20, 20]
  second = _run_group(builder, (0, 1), workdirs, steps=40)
  assert [o.summary['learner_steps'] for o in second] == [40, 40]
  # Resumed seed 0 equals seed 0 trained 40 updates in one go.
  _run_group(builder, (0,), [str(tmp_path / 'straight')], steps=40)
  latest = lambda w: checkpointing.Checkpointer(os.path.join(w, 'checkpoints')).restore_latest()
  resumed, straight = latest(workdirs[0]), latest(str(tmp_path / 'straight'))
  assert resumed[0] == straight[0] == 40
  _assert_trees_close(resumed[1], straight[1], 'resumed against straight')
  # A third seed at step 0 beside the finished two: the finished ones are only reported.
  third = _run_group(builder, (0, 1, 2), workdirs + [str(tmp_path / 'seed_2')], steps=40)
  assert [o.summary['learner_steps'] for o in third] == [40, 40, 40]
  with open(os.path.join(workdirs[0], 'learner.csv')) as f:
    assert len(f.read().strip().splitlines()) == 1 + 4  # Not trained again.


@pytest.mark.slow
def test_evaluation_checkpoints_are_kept_past_pruning_and_restore(tmp_path):
  builder = _builder('bc_safe')
  workdirs = [str(tmp_path / f'seed_{s}') for s in (0, 1)]
  _run_group(builder, (0, 1), workdirs, steps=60)
  assert not os.path.exists(os.path.join(workdirs[0], offline_training.EVALUATION_CHECKPOINTS))
  kept = [str(tmp_path / f'kept_{s}') for s in (0, 1)]
  _run_group(builder, (0, 1), kept, steps=40, keep=True)
  _run_group(builder, (0, 1), kept, steps=100, keep=True)  # Resumed: past 3 checkpoints.
  for workdir, plain in zip(kept, workdirs):
    run_ckpts = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
    evals = checkpointing.Checkpointer(
        os.path.join(workdir, offline_training.EVALUATION_CHECKPOINTS))
    assert evals.steps() == [20, 40, 60, 80, 100]  # Every evaluation's, 40 once.
    assert len(run_ckpts.steps()) == 3 and run_ckpts.steps()[-1] == 100
    step, state, extra = evals.restore(60)
    assert step == 60 and extra['counters']['learner_steps'] == 60
    # The kept step-60 state is the one a run without copies had at 60.
    _assert_trees_close(state, checkpointing.Checkpointer(
        os.path.join(plain, 'checkpoints')).restore_latest()[1], 'kept against plain')


def test_seeds_at_different_steps_are_refused(tmp_path):
  builder = _builder('bc_safe')
  _run_group(builder, (0,), [str(tmp_path / 'seed_0')], steps=20)
  with pytest.raises(seed_group.LockstepError, match='different learner steps'):
    _run_group(builder, (0, 1), [str(tmp_path / 'seed_0'), str(tmp_path / 'seed_1')],
               steps=40)


@pytest.mark.slow
def test_a_member_failing_its_check_stops_the_group_saying_which():
  builder = _builder('cpq')
  builder = type(builder)(dataclasses.replace(builder.config, detector_gate=True,
                                              detector_min_uniform_flagged=1.0),
                          tiny_cmdp.OBSERVATION_SIZE, tiny_cmdp.ACTION_SIZE)
  train, held = data.split_held_out(_DATA, 0.25)
  group = seed_group.SeedGroup(
      [builder.make_learner(None, jax.random.PRNGKey(s), held_out=held) for s in (0, 1)],
      data.make_group_iterator(train, builder.iterator_batch_size, (0, 1)))
  group.step()
  group.step()  # CPQ's CVAE phase: 10 updates.
  from cpq_acme.learning import ood_detector
  with pytest.raises(ood_detector.DetectorError, match='member 0 of the seed group'):
    group.step()
