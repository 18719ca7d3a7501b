"""Tests of cpq_acme.datasets.data on tiny RLDS datasets written here in the builders' format."""

import glob
import os

import numpy as np
import pytest
import tensorflow as tf
import tensorflow_datasets as tfds

from cpq_acme.datasets import data
from cpq_acme import types

OBS, ACT = 3, 2
# (policy, number of transitions, terminal?) of each episode; an episode of T
# transitions has T + 1 steps, the last holding the final observation only.
EPISODES = (('safe', 4, False), ('unsafe', 3, True), ('safe', 5, False), ('unsafe', 1, False))


def _episode(index: int):
  policy, length, terminal = EPISODES[index]
  steps = length + 1
  t = np.arange(steps, dtype=np.float32)
  # Every value encodes (episode, step) so that pairing mistakes show.
  code = 100.0 * index + t
  discount = np.ones(steps, np.float32)
  if terminal:
    discount[length - 1] = 0.0  # The last transition ends in a terminal state.
  dummy = np.arange(steps) == length
  return {
      'policy': policy,
      'episode_return': float(code[:-1].sum()),
      'episode_cost': float(length * 0.5),
      'discounted_cost': float(index),
      'seed': index,
      'episode_id': index,
      'steps': {
          'observation': code[:, None] + np.arange(OBS, dtype=np.float32) / 10,
          'action': np.where(dummy[:, None], 0.0, -code[:, None]) * np.ones((1, ACT), np.float32),
          'reward': np.where(dummy, 0.0, code).astype(np.float32),
          'discount': discount,
          'is_first': t == 0,
          'is_last': dummy,
          'is_terminal': dummy & terminal,
          'cost': np.where(dummy, 0.0, 0.5).astype(np.float32),
      },
  }


def _step_features(with_cost: bool = True):
  features = {
      'observation': tfds.features.Tensor(shape=(OBS,), dtype=np.float32),
      'action': tfds.features.Tensor(shape=(ACT,), dtype=np.float32),
      'reward': np.float32,
      'discount': np.float32,
      'is_first': np.bool_,
      'is_last': np.bool_,
      'is_terminal': np.bool_,
  }
  if with_cost:
    features['cost'] = np.float32
  return features


class TinyCostDataset(tfds.core.GeneratorBasedBuilder):
  """Four short episodes in the project's RLDS format."""

  VERSION = tfds.core.Version('1.0.0')
  WITH_COST = True

  def _info(self):
    return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({
        'policy': tfds.features.Text(),
        'episode_return': np.float32,
        'episode_cost': np.float32,
        'discounted_cost': np.float32,
        'seed': np.int64,
        'episode_id': np.int64,
        'steps': tfds.features.Dataset(_step_features(self.WITH_COST)),
    }))

  def _split_generators(self, dl_manager):
    del dl_manager
    return {'train': self._generate_examples()}

  def _generate_examples(self):
    for i in range(len(EPISODES)):
      episode = _episode(i)
      if not self.WITH_COST:
        del episode['steps']['cost']
      yield i, episode


class TinyNoCostDataset(TinyCostDataset):
  """The same episodes without the per-step cost."""

  WITH_COST = False


def _build(builder_class, root) -> str:
  builder = builder_class(data_dir=str(root))
  builder.download_and_prepare()
  return builder.data_dir


@pytest.fixture(scope='module')
def dataset_dir(tmp_path_factory):
  return _build(TinyCostDataset, tmp_path_factory.mktemp('tiny'))


def _expected(selection: str) -> types.Transition:
  fields = {name: [] for name in types.Transition._fields}
  for i, (policy, length, _) in enumerate(EPISODES):
    if selection not in ('all', policy):
      continue
    steps = _episode(i)['steps']
    for name in ('observation', 'action', 'reward', 'cost', 'discount'):
      fields[name].append(steps[name][:length])
    fields['next_observation'].append(steps['observation'][1:])
  return types.Transition(**{k: np.concatenate(v) for k, v in fields.items()})


@pytest.mark.parametrize('selection', ['all', 'safe', 'unsafe'])
def test_load_transitions_pairs_consecutive_steps(dataset_dir, selection):
  transitions = data.load_transitions(dataset_dir, selection)
  expected = _expected(selection)
  assert data.num_transitions(transitions) == expected.reward.shape[0]
  # TFDS stores episodes in an order of its own; every reward is distinct, so sort by it.
  order, expected_order = np.argsort(transitions.reward), np.argsort(expected.reward)
  for name, value in transitions._asdict().items():
    assert value.dtype == np.float32, name
    np.testing.assert_array_equal(value[order], getattr(expected, name)[expected_order],
                                  err_msg=name)


@pytest.mark.parametrize('threshold', [None, 1.0])   # Episode i's discounted cost is i.
def test_several_selections_from_one_read_are_each_loaded_alone(dataset_dir, threshold):
  """`load_selections` (one read of the files) gives each selection what `load_transitions`
  gives it alone, by label and by discounted cost, in the same order."""
  both = data.load_selections(dataset_dir, ('all', 'safe', 'safe'), cost_threshold=threshold)
  assert list(both) == ['all', 'safe']
  for selection, transitions in both.items():
    alone = data.load_transitions(dataset_dir, selection, cost_threshold=threshold)
    for name, value in transitions._asdict().items():
      np.testing.assert_array_equal(value, getattr(alone, name), err_msg=name)
  only = data.load_selections(dataset_dir, ('unsafe', 'safe'), cost_threshold=threshold)
  assert data.num_transitions(only['unsafe']) + data.num_transitions(only['safe']) == (
      data.num_transitions(both['all']))
  with pytest.raises(data.DatasetError, match='unknown selection'):
    data.load_selections(dataset_dir, ('all', 'medium'))


def test_load_transitions_keeps_terminal_discount_and_no_cross_episode_pairs(dataset_dir):
  transitions = data.load_transitions(dataset_dir)
  assert transitions.reward.shape == transitions.cost.shape == transitions.discount.shape == (13,)
  # Observation and next observation always come from the same episode, one step apart.
  np.testing.assert_allclose(transitions.next_observation - transitions.observation, 1.0, rtol=1e-5)
  assert np.sum(transitions.discount == 0.0) == 1
  # The terminal transition is the last one of episode 1 (reward 100 + 2).
  assert transitions.reward[transitions.discount == 0.0] == 102.0
  # No dummy (last-step) action or cost is ever a transition's.
  assert np.all(transitions.cost == 0.5)


def test_load_transitions_finds_the_dataset_below_a_data_dir(dataset_dir):
  root = os.path.dirname(os.path.dirname(dataset_dir))  # data_dir/tiny_cost_dataset/1.0.0
  transitions = data.load_transitions(root, 'safe')
  assert data.num_transitions(transitions) == 9


def test_missing_directory_is_one_line_error(tmp_path):
  with pytest.raises(data.DatasetError, match='does not exist') as info:
    data.load_transitions(str(tmp_path / 'nowhere'))
  assert '\n' not in str(info.value)
  with pytest.raises(data.DatasetError, match='no TFDS dataset'):
    data.load_transitions(str(tmp_path))


def test_missing_cost_feature_is_one_line_error(tmp_path):
  directory = _build(TinyNoCostDataset, tmp_path)
  with pytest.raises(data.DatasetError, match='steps/cost') as info:
    data.load_transitions(directory)
  assert '\n' not in str(info.value)


def test_corrupt_records_are_one_line_error(dataset_dir, tmp_path):
  corrupt = str(tmp_path / 'corrupt')
  tf.io.gfile.makedirs(corrupt)
  for path in glob.glob(os.path.join(dataset_dir, '*')):
    tf.io.gfile.copy(path, os.path.join(corrupt, os.path.basename(path)))
  (record,) = glob.glob(os.path.join(corrupt, '*.tfrecord*'))
  with open(record, 'r+b') as f:
    size = f.seek(0, 2)
    f.seek(size // 2)
    f.write(b'\xff' * 64)
  with pytest.raises(data.DatasetError, match='unreadable or corrupt') as info:
    data.load_transitions(corrupt)
  assert '\n' not in str(info.value)


def test_unreadable_info_is_one_line_error(dataset_dir, tmp_path):
  broken = tmp_path / 'broken'
  broken.mkdir()
  (broken / 'dataset_info.json').write_text('{not json')
  with pytest.raises(data.DatasetError, match='cannot read dataset') as info:
    data.load_transitions(str(broken))
  assert '\n' not in str(info.value)


def test_bad_selection_and_split(dataset_dir):
  with pytest.raises(data.DatasetError, match='unknown selection'):
    data.load_transitions(dataset_dir, 'medium')
  with pytest.raises(data.DatasetError, match="no split 'test'"):
    data.load_transitions(dataset_dir, split='test')


def test_empty_selection_is_an_error(tmp_path):

  class TinySafeOnlyDataset(TinyCostDataset):
    def _generate_examples(self):
      yield 0, _episode(0)

  directory = _build(TinySafeOnlyDataset, tmp_path)
  assert data.num_transitions(data.load_transitions(directory, 'safe')) == 4
  with pytest.raises(data.DatasetError, match="selection 'unsafe'"):
    data.load_transitions(directory, 'unsafe')


def test_check_spec(dataset_dir):
  transitions = data.load_transitions(dataset_dir)
  data.check_spec(transitions, OBS, ACT, 'tiny', 'walker')
  with pytest.raises(data.DatasetError,
                     match='dataset tiny has observation size 3 but environment walker has 24'):
    data.check_spec(transitions, 24, ACT, 'tiny', 'walker')
  with pytest.raises(data.DatasetError, match='action size 2 but environment walker has 6'):
    data.check_spec(transitions, OBS, 6, 'tiny', 'walker')
  with pytest.raises(data.DatasetError, match='cost has shape'):
    data.check_spec(transitions._replace(cost=transitions.cost[:-1]), OBS, ACT, 'tiny')
  with pytest.raises(data.DatasetError, match='float64'):
    data.check_spec(transitions._replace(reward=transitions.reward.astype(np.float64)),
                    OBS, ACT, 'tiny')


def test_dataset_summary(dataset_dir):
  summary = data.dataset_summary(dataset_dir)
  assert summary['safe']['episodes'] == 2
  assert summary['unsafe']['episodes'] == 2
  assert summary['all']['episodes'] == 4
  assert summary['safe']['episode_cost'] == pytest.approx((4 * 0.5 + 5 * 0.5) / 2)
  assert summary['unsafe']['discounted_cost'] == pytest.approx((1 + 3) / 2)
  returns = [_episode(i)['episode_return'] for i in (1, 3)]
  assert summary['unsafe']['episode_return'] == pytest.approx(np.mean(returns))
  assert summary['unsafe']['return_min'] == pytest.approx(min(returns))
  assert summary['unsafe']['return_max'] == pytest.approx(max(returns))
  every = [_episode(i)['episode_return'] for i in range(4)]
  assert data.return_range(summary) == pytest.approx((min(every), max(every)))


def _arrays(n: int, seed: int = 0) -> types.Transition:
  rng = np.random.default_rng(seed)
  index = np.arange(n, dtype=np.float32)
  return types.Transition(
      observation=np.stack([index, index + 0.5], axis=1),
      action=rng.uniform(-1, 1, (n, 1)).astype(np.float32),
      reward=index, cost=-index, discount=np.ones(n, np.float32),
      next_observation=np.stack([index + 1, index + 1.5], axis=1))


def test_make_iterator_batches_are_rows_of_the_arrays():
  transitions = _arrays(50)
  batch = next(data.make_iterator(transitions, batch_size=64, seed=3))
  assert isinstance(batch, types.Transition)
  assert batch.observation.shape == (64, 2) and batch.reward.shape == (64,)
  assert batch.observation.dtype == np.float32
  rows = batch.reward.astype(int)
  for name, value in batch._asdict().items():
    np.testing.assert_array_equal(value, getattr(transitions, name)[rows], err_msg=name)


def test_make_iterator_is_deterministic_per_seed_and_uniform():
  transitions = _arrays(20)
  iterator = data.make_iterator(transitions, 500, seed=7)
  first = [next(iterator).reward for _ in range(4)]
  again = data.make_iterator(transitions, 500, seed=7)
  other = data.make_iterator(transitions, 500, seed=8)
  for batch in first:
    np.testing.assert_array_equal(batch, next(again).reward)
  assert not np.array_equal(first[0], next(other).reward)
  # Consecutive batches differ, and indices cover every transition about uniformly.
  assert not np.array_equal(first[0], first[1])
  counts = np.bincount(np.concatenate(first).astype(int), minlength=20)
  assert counts.sum() == 2000
  assert counts.min() > 60 and counts.max() < 150  # Expected 100 each (sd about 10).
  # A resumed run starts at batch k and sees what an unstopped one would.
  resumed = data.make_iterator(transitions, 500, seed=7, start=2)
  np.testing.assert_array_equal(next(resumed).reward, first[2])


def test_make_iterator_errors():
  with pytest.raises(data.DatasetError, match='empty'):
    data.make_iterator(_arrays(0), 8, 0)
  with pytest.raises(ValueError, match='batch_size'):
    data.make_iterator(_arrays(4), 0, 0)


def test_state_overlap_tells_one_distribution_from_disjoint_clusters():
  rng = np.random.default_rng(0)
  a, b = rng.normal(size=(3000, 6)), rng.normal(size=(3000, 6))
  same = data.state_overlap(a, b, size=1000)
  assert all(0.4 < share < 0.6 for share in same), same
  apart = data.state_overlap(a, b + 6.0, size=1000)
  assert apart == (0.0, 0.0)
  half = data.state_overlap(a, np.concatenate([b[:1500], b[1500:] + 6.0]), size=1000)
  # Half of b lies on a's distribution: near a, one state in three is b's.
  assert all(0.25 < share < 0.42 for share in half), half


def test_discounted_to_go():
  g = data.discounted_to_go(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 1.0]), 0.5)
  np.testing.assert_allclose(g, [1.0 + 0.5 * 2.0, 2.0, 3.0])  # A terminal stops the sum.
  constant = data.discounted_to_go(np.ones(1000), np.ones(1000), 0.99)
  assert constant[0] == pytest.approx((1 - 0.99 ** 1000) / (1 - 0.99))


def test_far_from_end_marks_the_steps_whose_cost_to_go_the_end_barely_cuts():
  assert data.horizon(0.99) == 459  # 0.99^459 < 1% < 0.99^458.
  assert 0.99 ** 459 < 0.01 < 0.99 ** 458
  far = data.far_from_end(1000, 0.99)
  assert far.sum() == 1000 - 459 + 1 and far[:542].all() and not far[542:].any()
  cut = data.discounted_to_go(np.ones(1000), np.ones(1000), 0.99)
  full = 1 / (1 - 0.99)  # What a critic bootstrapping through the time limit estimates.
  assert np.all(cut[far] > 0.99 * full) and np.all(cut[~far] <= 0.99 * full)
  assert not data.far_from_end(300, 0.99).any()
  assert data.far_from_end(10, 0.5, tolerance=0.1).sum() == 10 - 4 + 1  # 0.5^4 < 0.1 < 0.5^3.


def test_steps_to_go_flattens_episodes_with_their_own_sums():
  def episode(n, cost):
    return types.Transition(
        observation=np.arange(n, dtype=np.float32)[:, None], action=np.zeros((n, 1), np.float32),
        reward=np.ones(n, np.float32), cost=np.full(n, cost, np.float32),
        discount=np.ones(n, np.float32), next_observation=np.zeros((n, 1), np.float32))
  steps = data.steps_to_go([episode(600, 1.0), episode(3, 2.0)], 0.99)
  assert len(steps.transitions.reward) == len(steps.cost_to_go) == 603
  np.testing.assert_array_equal(steps.transitions.observation[600:, 0], [0, 1, 2])
  np.testing.assert_allclose(steps.cost_to_go[600:], [2 + 2 * 0.99 + 2 * 0.99 ** 2,
                                                      2 + 2 * 0.99, 2])  # Its own episode only.
  np.testing.assert_allclose(steps.reward_to_go[:600],
                             data.discounted_to_go(np.ones(600), np.ones(600), 0.99))
  np.testing.assert_array_equal(steps.far_from_end,
                                np.concatenate([data.far_from_end(600, 0.99), [False] * 3]))


@pytest.mark.slow
def test_state_overlap_command(small_cheetah_data_dir, tmp_path):
  import subprocess
  import sys
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  script = os.path.join(root, 'launch', 'analyses', 'state_overlap.py')
  output = tmp_path / 'overlap.csv'
  proc = subprocess.run([sys.executable, script, '--domains', 'cheetah', '--dataset_config',
                         'small', '--data_dir', small_cheetah_data_dir, '--states', '500',
                         '--output', str(output)], capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  import csv
  with open(output, newline='') as f:
    (row,) = list(csv.DictReader(f))
  assert row['dataset'] == 'mixed_cheetah/small' and row['states'] == '500'
  assert 0.0 <= float(row['safe_near_unsafe']) <= 1.0
  assert 0.3 < float(row['control_safe_halves']) < 0.7  # One policy's episodes: ~0.5.
  bad = subprocess.run([sys.executable, script, '--domains', 'pendulum'],
                       capture_output=True, text=True, timeout=300)
  assert bad.returncode != 0 and 'Traceback' not in bad.stderr
  assert bad.stderr.strip().splitlines()[-1].startswith('error: ')
