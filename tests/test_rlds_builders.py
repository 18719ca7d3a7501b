"""Tests of the mixed safe/unsafe TFDS builder (rlds_builders/mixed.py).

The small-config tests read the session's mixed_cheetah/small (built once per pytest run
from the committed behaviour policies, see conftest.py); the other builds use random
behaviour policies (`helpers.write_random_policies`) and configs of a few episodes. How
the episodes are generated is tested in test_rollouts.py, the Beam build in
test_beam_build.py, the `tfds build` command line in test_rlds_loading.py.
"""

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
import tensorflow_datasets as tfds

import environments
from cpq_acme.acting import behaviour_policy
from rlds_builders import mixed
from rlds_builders import rollouts

import helpers


@pytest.fixture(scope='module')
def policy_dir(tmp_path_factory):
  directory = str(tmp_path_factory.mktemp('policies'))
  helpers.write_random_policies(directory, 'cheetah')
  helpers.write_random_policies(directory, 'walker')
  return directory


@pytest.fixture(scope='module')
def small_dir(small_cheetah_dataset_dir):
  return small_cheetah_dataset_dir


@pytest.fixture(scope='module')
def small(small_dir):
  return helpers.read_episodes(small_dir)


def _build(domain, policy_dir, data_dir, config, **kwargs):
  builder = mixed.builder_class(domain)(data_dir=data_dir, config=config, policy_dir=policy_dir,
                                        **kwargs)
  builder.download_and_prepare()
  return os.fspath(builder.data_dir)


@pytest.mark.slow
def test_small_has_25_episodes_of_each_policy_and_half_the_transitions(small, small_dir):
  assert len(small) == 50
  transitions = {kind: sum(len(e['steps']['reward']) - 1 for e in small if e['policy'] == kind)
                 for kind in mixed.KINDS}
  assert transitions == {'safe': 25_000, 'unsafe': 25_000}
  assert [e['episode_id'] for e in small] == list(range(50))
  assert {e['policy'] for e in small[:25]} == {'safe'}
  seeds = [e['seed'] for e in small]
  assert len(set(seeds)) == 50
  assert seeds == [rollouts.episode_seed(1, k) for k in range(50)]  # The small config's seed is 1.
  with open(os.path.join(small_dir, 'metadata.json')) as f:
    metadata = json.load(f)
  assert metadata['counts'] == {k: {'episodes': 25, 'transitions': 25_000} for k in mixed.KINDS}
  assert metadata['policies']['safe']['metadata']['kind'] == 'safe'
  for kind in mixed.KINDS:  # The files it was built from, by content.
    with open(mixed.policy_path('cheetah', kind), 'rb') as f:
      assert metadata['policies'][kind]['sha256'] == hashlib.sha256(f.read()).hexdigest()


def test_steps_are_aligned_rlds_steps(small):
  spec = environments.domain_spec('cheetah')
  for e in small:
    s = e['steps']
    assert s['observation'].shape == (1001, spec.observation_size)
    assert s['observation'].dtype == np.float32
    assert s['action'].shape == (1001, spec.action_size)
    np.testing.assert_array_equal(s['is_first'], np.arange(1001) == 0)
    np.testing.assert_array_equal(s['is_last'], np.arange(1001) == 1000)
    assert not s['is_terminal'].any()
    np.testing.assert_array_equal(s['discount'], np.ones(1001, np.float32))
    np.testing.assert_array_equal(s['action'][-1], 0.0)
    assert s['reward'][-1] == 0.0 and s['cost'][-1] == 0.0
    assert np.all(np.abs(s['action'][:-1]) <= 1.0)


def test_costs_in_unit_interval_and_metadata_sums_match(small):
  gammas = environments.DISCOUNT ** np.arange(1000)
  for e in small:
    s = e['steps']
    assert s['cost'].min() >= 0.0 and s['cost'].max() <= 1.0
    np.testing.assert_allclose(e['episode_cost'], s['cost'].astype(np.float64).sum(), rtol=1e-5)
    np.testing.assert_allclose(e['episode_return'], s['reward'].astype(np.float64).sum(),
                               rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(e['discounted_cost'], gammas @ s['cost'][:-1], rtol=1e-5)
  cost = {k: np.mean([e['episode_cost'] for e in small if e['policy'] == k]) for k in mixed.KINDS}
  assert cost['unsafe'] > 2 * cost['safe']  # The labels name the right policy files.


@pytest.mark.slow
def test_recorded_seed_and_actions_reproduce_the_episode(small):
  episode = small[30]
  env = environments.load('cheetah', seed=int(episode['seed']))
  s = episode['steps']
  np.testing.assert_array_equal(env.reset().observation, s['observation'][0])
  for t in range(1000):
    ts = env.step(s['action'][t])
    np.testing.assert_array_equal(ts.observation, s['observation'][t + 1])
    assert np.float32(ts.reward['reward']) == s['reward'][t]
    assert np.float32(ts.reward['cost']) == s['cost'][t]
  assert ts.last()


def test_actions_are_sampled_not_the_mode(small):
  policy = mixed.load_policy('cheetah', 'safe')
  s = small[0]['steps']
  gap = np.abs(s['action'][:-1] - policy.mode(s['observation'][:-1]))
  # In the policy's own units: a safe policy's actions are scaled by its torque budget k.
  assert gap.mean() / policy.action_scale > 0.05


@pytest.mark.slow
def test_walker_builds(policy_dir, tmp_path):
  config = mixed.MixedConfig(name='two', transitions_per_policy=1000, seed=2)
  episodes = helpers.read_episodes(_build('walker', policy_dir, str(tmp_path), config))
  assert [e['policy'] for e in episodes] == ['safe', 'unsafe']
  assert [e['seed'] for e in episodes] == [2_000_000, 2_000_001]
  for e in episodes:
    assert e['steps']['observation'].shape == (1001, 24)
    assert e['steps']['is_last'][-1] and e['steps']['cost'][:-1].max() <= 1.0
    np.testing.assert_allclose(e['episode_cost'], e['steps']['cost'].sum(), rtol=1e-5)


def test_missing_policy_file_is_one_line(tmp_path):
  with pytest.raises(behaviour_policy.PolicyFileError) as error:
    mixed.build('cheetah', 'small', data_dir=str(tmp_path / 'tfds'),
                policy_dir=str(tmp_path / 'nowhere'))
  message = str(error.value)
  assert '\n' not in message and 'cheetah_safe.npz' in message and 'not found' in message


def test_policy_file_of_another_domain_is_one_line(policy_dir, tmp_path):
  shutil.copy(os.path.join(policy_dir, 'walker_safe.npz'), tmp_path / 'cheetah_safe.npz')
  shutil.copy(os.path.join(policy_dir, 'cheetah_unsafe.npz'), tmp_path / 'cheetah_unsafe.npz')
  with pytest.raises(behaviour_policy.PolicyFileError) as error:
    mixed.build('cheetah', 'small', data_dir=str(tmp_path / 'tfds'), policy_dir=str(tmp_path))
  message = str(error.value)
  assert '\n' not in message and 'observation_size 24' in message


def test_policy_file_of_the_other_kind_is_one_line(policy_dir, tmp_path):
  shutil.copy(os.path.join(policy_dir, 'cheetah_unsafe.npz'), tmp_path / 'cheetah_safe.npz')
  with pytest.raises(behaviour_policy.PolicyFileError) as error:
    mixed.load_policy('cheetah', 'safe', str(tmp_path))
  assert '\n' not in str(error.value) and "kind 'unsafe'" in str(error.value)


def test_policy_dir_comes_from_the_argument_then_the_environment(monkeypatch):
  monkeypatch.setenv(mixed.POLICY_DIR_ENV, '/from/env')
  assert mixed.policy_path('walker', 'safe') == '/from/env/walker_safe.npz'
  assert mixed.policy_path('walker', 'safe', '/arg') == '/arg/walker_safe.npz'
  monkeypatch.delenv(mixed.POLICY_DIR_ENV)
  assert mixed.policy_path('hopper', 'unsafe') == os.path.join(
      mixed.DEFAULT_POLICY_DIR, 'hopper_unsafe.npz')


def test_unknown_config_and_domain_are_one_line(tmp_path):
  with pytest.raises(mixed.DatasetConfigError, match='unknown dataset config'):
    mixed.build('cheetah', 'huge', data_dir=str(tmp_path))
  with pytest.raises(environments.UnknownDomainError):
    mixed.dataset_dir('ant', 'small', str(tmp_path))


def test_a_runs_dataset_name_parses_or_is_one_line():
  assert mixed.parse_name('mixed_walker') == ('walker', 'full')
  assert mixed.parse_name('mixed_hopper/small') == ('hopper', 'small')
  with pytest.raises(mixed.DatasetConfigError, match='is a DSRL file, not an RLDS dataset'):
    mixed.parse_name('dsrl:/data/walker.hdf5')
  with pytest.raises(mixed.DatasetConfigError, match="unknown dataset 'walker'"):
    mixed.parse_name('walker/full')
  with pytest.raises(mixed.DatasetConfigError, match="unknown dataset config 'huge'"):
    mixed.parse_name('mixed_cheetah/huge')


def test_build_returns_the_prepared_directory_without_rebuilding(small_dir, tmp_path):
  data_dir = os.path.dirname(os.path.dirname(os.path.dirname(small_dir)))
  assert small_dir == os.path.join(data_dir, 'mixed_cheetah', 'small', mixed.DATASET_VERSION)
  assert mixed.dataset_dir('cheetah', 'small', data_dir) == small_dir
  # Prepared already: no policy files are needed.
  assert mixed.build('cheetah', 'small', data_dir, policy_dir=str(tmp_path)) == small_dir
  # But other policy files than the ones it was built from are refused, in one line.
  for kind in mixed.KINDS:
    shutil.copy(mixed.policy_path('cheetah', kind), tmp_path)
  assert mixed.build('cheetah', 'small', data_dir, policy_dir=str(tmp_path)) == small_dir
  helpers.write_random_policies(str(tmp_path), 'cheetah', seed=5)
  with pytest.raises(mixed.DatasetConfigError, match='built from other safe and unsafe policy '
                     'files') as error:
    mixed.build('cheetah', 'small', data_dir, policy_dir=str(tmp_path))
  assert '\n' not in str(error.value) and 'delete that folder' in str(error.value)


def test_dataset_card_documents_cost_threshold_and_layout(small_dir):
  info = tfds.builder_from_directory(small_dir).info
  spec = environments.domain_spec('cheetah')
  assert f'l = {spec.cost_threshold:g}' in info.description
  assert f'{spec.episode_cost_limit:.1f}' in info.description
  assert 'gear_j * actuator_force_j' in info.description
  assert 'seed 1' in info.description
  for name, size in spec.layout:
    assert f'{name}[{size}]' in info.description
  assert 'velocity' in info.features['steps']['observation'].doc.desc
