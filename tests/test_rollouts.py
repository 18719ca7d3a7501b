"""Tests of how the mixed datasets' episodes are generated (rlds_builders/rollouts.py).

The behaviour policies are random (`helpers.write_random_policies`); the episodes are
generated in memory, without TFDS.
"""

import hashlib
import os

import numpy as np
import pytest

import environments
from cpq_acme.acting import behaviour_policy
from rlds_builders import mixed
from rlds_builders import rollouts

import helpers


@pytest.fixture(scope='module')
def policy_paths(tmp_path_factory):
  directory = str(tmp_path_factory.mktemp('policies'))
  helpers.write_random_policies(directory, 'cheetah')
  return {kind: os.path.join(directory, f'cheetah_{kind}.npz') for kind in rollouts.KINDS}


def test_plan_hands_out_safe_ids_first_in_groups_of_at_most_num_envs():
  config = mixed.MixedConfig(name='plan', transitions_per_policy=3000, seed=0)
  tasks, next_id = rollouts.plan_tasks(config, num_envs=2)
  assert tasks == [rollouts.EpisodeTask('safe', (0, 1)), rollouts.EpisodeTask('safe', (2,)),
                   rollouts.EpisodeTask('unsafe', (3, 4)), rollouts.EpisodeTask('unsafe', (5,))]
  assert next_id == 6
  # A top-up: whole episodes for what is missing, with the next free ids.
  tasks, next_id = rollouts.plan_tasks(config, 2, done={'safe': 3000, 'unsafe': 2500},
                                       next_id=6)
  assert tasks == [rollouts.EpisodeTask('unsafe', (6,))] and next_id == 7
  assert rollouts.plan_tasks(config, 2, done={'safe': 3000, 'unsafe': 3001}, next_id=7) == ([], 7)
  # Transitions are counted in whole episodes, rounded up.
  partial = mixed.MixedConfig(name='partial', transitions_per_policy=1500, seed=0)
  tasks, next_id = rollouts.plan_tasks(partial, 25)
  assert tasks == [rollouts.EpisodeTask('safe', (0, 1)), rollouts.EpisodeTask('unsafe', (2, 3))]


def test_plan_refuses_more_episodes_than_distinct_seeds():
  episodes = rollouts.EPISODE_SEED_STRIDE // 2 + 1
  config = mixed.MixedConfig(name='huge', seed=0,
                             transitions_per_policy=episodes * environments.EPISODE_LENGTH)
  with pytest.raises(rollouts.DatasetConfigError, match='seeds would repeat'):
    rollouts.plan_tasks(config, num_envs=10_000)


def test_episode_seeds_are_distinct_across_configs():
  assert rollouts.episode_seed(0, 5) == 5
  assert rollouts.episode_seed(3, 7) == 3 * rollouts.EPISODE_SEED_STRIDE + 7
  assert rollouts.episode_seed(1, 0) > rollouts.episode_seed(0, rollouts.EPISODE_SEED_STRIDE - 1)


def test_reseeded_environments_give_the_episodes_of_fresh_ones():
  envs = rollouts.Envs('cheetah', 1)
  action = np.full(environments.domain_spec('cheetah').action_size, 0.3, np.float32)
  for seed in (11, 12):
    fresh = environments.load('cheetah', seed=seed)
    np.testing.assert_array_equal(envs.reset(0, seed).observation, fresh.reset().observation)
    for _ in range(5):
      np.testing.assert_array_equal(envs.envs[0].step(action).observation,
                                    fresh.step(action).observation)


@pytest.mark.parametrize('terminate', [False, True])
def test_rollout_ends_episodes_as_rlds_steps(policy_paths, terminate):
  """Episodes of 5 and 6 steps, ended by a time limit (truncation) or a termination."""
  policy = behaviour_policy.load(policy_paths['safe'])
  envs = rollouts.Envs('cheetah', 2)
  envs.envs = [helpers.TimeLimit(env, 5 + i, terminate) for i, env in enumerate(envs.envs)]
  episodes = rollouts.rollout(envs, policy, 'safe', (4, 9), config_seed=3)
  assert [e['episode_id'] for e in episodes] == [4, 9]
  assert [e['seed'] for e in episodes] == [rollouts.episode_seed(3, 4), rollouts.episode_seed(3, 9)]
  for T, episode in zip((5, 6), episodes):
    steps = episode['steps']
    assert {k: v.shape[0] for k, v in steps.items()} == {k: T + 1 for k in steps}
    np.testing.assert_array_equal(steps['is_first'], np.arange(T + 1) == 0)
    np.testing.assert_array_equal(steps['is_last'], np.arange(T + 1) == T)
    np.testing.assert_array_equal(steps['is_terminal'], (np.arange(T + 1) == T) & terminate)
    # discount_i is the discount of timestep i+1; the last step's is 0 only after a termination.
    expected = np.ones(T + 1, np.float32)
    if terminate:
      expected[T - 1:] = 0.0
    np.testing.assert_array_equal(steps['discount'], expected)
    np.testing.assert_array_equal(steps['action'][T], 0.0)
    assert steps['reward'][T] == 0.0 and steps['cost'][T] == 0.0
    assert episode['policy'] == 'safe'
    assert episode['episode_cost'] == pytest.approx(steps['cost'][:T].sum(), rel=1e-6)


def test_rollout_needs_an_environment_per_episode(policy_paths):
  policy = behaviour_policy.load(policy_paths['safe'])
  with pytest.raises(ValueError, match='3 episodes need 3 environments'):
    rollouts.rollout(rollouts.Envs('cheetah', 2), policy, 'safe', (0, 1, 2), config_seed=0)


@pytest.mark.slow
def test_same_seed_gives_identical_episodes_whatever_the_envs_and_workers(policy_paths):
  config = mixed.MixedConfig(name='tiny', transitions_per_policy=2 * environments.EPISODE_LENGTH,
                             seed=7)
  one = list(rollouts.generate_episodes('cheetah', config, policy_paths, num_envs=2,
                                        num_workers=1))
  two = list(rollouts.generate_episodes('cheetah', config, policy_paths, num_envs=1,
                                        num_workers=2))
  assert [e['episode_id'] for e in one] == [0, 1, 2, 3]
  assert [e['policy'] for e in one] == ['safe', 'safe', 'unsafe', 'unsafe']
  helpers.assert_same_episodes(one, two)


def test_another_seed_gives_other_episodes(policy_paths):
  config = mixed.MixedConfig(name='one', transitions_per_policy=1000, seed=7)
  other = mixed.MixedConfig(name='one', transitions_per_policy=1000, seed=8)
  a = next(rollouts.generate_episodes('cheetah', config, policy_paths, num_envs=1))
  b = next(rollouts.generate_episodes('cheetah', other, policy_paths, num_envs=1))
  assert a['seed'] != b['seed']
  assert not np.array_equal(a['steps']['observation'], b['steps']['observation'])


def test_single_threaded_blas_restores_the_thread_count():
  functions = rollouts._openblas_thread_functions()  # pylint: disable=protected-access
  if functions is None:
    pytest.skip("numpy's OpenBLAS was not found")
  get, _ = functions
  before = get()
  with rollouts.single_threaded_blas():
    assert get() == 1
  assert get() == before


# The actions of mixed_walker/small's first episode (safe policy, seed 1, id 0) as every
# x86-64 CPU with AVX2 builds them, OpenBLAS's kernels pinned: measured with the Zen and
# Haswell kernels (AVX2) and, pinned, on an AVX-512 CPU. Unpinned, that CPU's own
# (Cooperlake) kernels gave 7a1bd00c39a3b1c7 at 29.9121, and other small datasets, and
# every smoke run's golden rows failed.
_WALKER_SMALL_FIRST_EPISODE = ('292cb449e80c6ed4', 29.90054702758789)


@pytest.mark.slow
def test_rollouts_run_in_workers_with_the_pinned_matmul_kernels():
  if not rollouts._cpu_runs_blas_core():  # pylint: disable=protected-access
    pytest.skip('not an x86-64 CPU with AVX2 and FMA: the kernels are left alone')
  before = os.environ.get('OPENBLAS_CORETYPE')
  paths = {kind: mixed.policy_path('walker', kind, mixed.DEFAULT_POLICY_DIR) for kind in rollouts.KINDS}
  task = rollouts.EpisodeTask('safe', (0,))
  with rollouts.rollout_pool(2, ('walker', paths, 1, 1)) as pool:
    assert pool.submit(rollouts.blas_core_name).result() == rollouts.ROLLOUT_BLAS_CORE
    # Two at once: the second starts the pool's second process, after the first call.
    results = [pool.submit(rollouts.run_in_worker, task) for _ in range(2)]
    episodes = [episode for result in results for episode in result.result()]
  assert os.environ.get('OPENBLAS_CORETYPE') == before   # This process's environment is kept.
  for episode in episodes:
    actions = np.ascontiguousarray(episode['steps']['action'])
    digest = hashlib.sha256(actions.tobytes()).hexdigest()[:16]
    assert (digest, float(episode['discounted_cost'])) == _WALKER_SMALL_FIRST_EPISODE
