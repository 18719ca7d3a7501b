"""DSRL arrays (cpq_acme/datasets/dsrl.py, launch/export_dsrl.py) round-trip against the RLDS episodes."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
import tensorflow_datasets as tfds

from cpq_acme.datasets import data
from cpq_acme.datasets import dsrl
from cpq_acme import types

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_arrays_mark_terminals_and_timeouts_per_episode():
  def episode(n, terminal_at=None):
    discount = np.ones(n, np.float32)
    if terminal_at is not None:
      discount[terminal_at] = 0.0
    z = np.arange(n, dtype=np.float32)
    return types.Transition(z[:, None], z[:, None], z, -z, discount, z[:, None] + 1)
  arrays = dsrl.to_arrays([episode(3), episode(2, terminal_at=1)])
  np.testing.assert_array_equal(arrays['timeouts'], [False, False, True, False, False])
  np.testing.assert_array_equal(arrays['terminals'], [False, False, False, False, True])
  back = dsrl.to_transitions(arrays)
  np.testing.assert_array_equal(back.discount, [1, 1, 1, 1, 0])
  np.testing.assert_array_equal(back.cost, [0, -1, -2, 0, -1])


@pytest.mark.slow
def test_export_round_trips_against_the_rlds_episodes(small_cheetah_data_dir, tmp_path):
  """launch/export_dsrl.py on mixed_cheetah/small: counts, first and last steps of each
  episode, a timeout at every episode end, costs, and the import direction."""
  path = str(tmp_path / 'cheetah.hdf5')
  proc = subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'export_dsrl.py'),
       '--dataset', 'mixed_cheetah/small', '--data_dir', small_cheetah_data_dir,
       '--output', path], capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-2000:]
  with h5py.File(path, 'r') as f:  # Read as DSRL's own code would: plain h5py.
    assert set(dsrl.KEYS) <= set(f.keys())
    assert f.attrs['dataset'] == 'mixed_cheetah/small'
    arrays = {k: np.asarray(f[k]) for k in dsrl.KEYS}
  assert arrays['terminals'].dtype == bool and arrays['observations'].dtype == np.float32

  # The RLDS episodes, read with tfds alone.
  from rlds_builders import mixed
  builder = tfds.builder_from_directory(mixed.dataset_dir('cheetah', 'small', small_cheetah_data_dir))
  episodes, steps = [], []
  for episode in builder.as_dataset(split='train', shuffle_files=False):
    whole = next(iter(episode.pop('steps').batch(100_000)))  # All T + 1 steps at once.
    steps.append({k: v.numpy() for k, v in whole.items()})
    episodes.append({k: v.numpy() for k, v in episode.items()})
  lengths = [len(s['reward']) - 1 for s in steps]       # T + 1 steps: T transitions.
  assert len(arrays['rewards']) == sum(lengths) == 50 * 1000
  ends = np.cumsum(lengths) - 1
  np.testing.assert_array_equal(np.flatnonzero(arrays['timeouts']), ends)
  assert not arrays['terminals'].any()                    # Time limits only.
  starts = np.concatenate([[0], ends[:-1] + 1])
  for episode, s, start, end in zip(episodes, steps, starts, ends):
    np.testing.assert_array_equal(arrays['observations'][start], s['observation'][0])
    np.testing.assert_array_equal(arrays['actions'][start], s['action'][0])
    np.testing.assert_array_equal(arrays['observations'][end], s['observation'][-2])
    np.testing.assert_array_equal(arrays['next_observations'][end], s['observation'][-1])
    np.testing.assert_array_equal(arrays['costs'][start:end + 1], s['cost'][:-1])
    np.testing.assert_allclose(arrays['costs'][start:end + 1].sum(), episode['episode_cost'],
                               rtol=1e-4)
    np.testing.assert_allclose(arrays['rewards'][start:end + 1].sum(), episode['episode_return'],
                               rtol=1e-4)
  # Next observations follow within an episode.
  inside = np.setdiff1d(np.arange(len(arrays['rewards']) - 1), ends)
  np.testing.assert_array_equal(arrays['next_observations'][inside],
                                arrays['observations'][inside + 1])

  # Import: the file gives back our transitions.
  ours = data.load_transitions(mixed.dataset_dir('cheetah', 'small', small_cheetah_data_dir))
  back = dsrl.to_transitions(dsrl.read_hdf5(path))
  for got, want in zip(back, ours):
    np.testing.assert_array_equal(got, want)
  # Without labels, choosing by discounted cost against l finds the safe policy's episodes.
  for selection in ('safe', 'unsafe'):
    labelled = data.load_transitions(
        mixed.dataset_dir('cheetah', 'small', small_cheetah_data_dir), selection=selection)
    chosen = dsrl.to_transitions(dsrl.select(dsrl.read_hdf5(path), selection, 35.0, 0.99))
    for got, want in zip(chosen, labelled):
      np.testing.assert_array_equal(got, want)

  # And launch/local.py trains on the file as on the RLDS dataset.
  workdir = str(tmp_path / 'run')
  proc = subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', 'bc_safe',
       '--domain', 'cheetah', '--dataset', path, '--workdir', workdir, '--steps', '20',
       '--eval_every', '20', '--eval_episodes', '1', '--noprogress',
       '--config', 'hidden=32x32,batch_size=32,updates_per_call=5'],
      capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert 'bc_safe on dsrl:' in proc.stdout and '(safe data: 25000 transitions)' in proc.stdout
  assert proc.stdout.strip().splitlines()[-1].startswith('final return')
  with open(os.path.join(workdir, 'run.json')) as f:
    assert json.load(f)['dataset'] == f'dsrl:{os.path.normpath(path)}'


def _episodes_with_costs(*costs_per_episode):
  """DSRL arrays of episodes with the given per-step costs (one timeout at each end)."""
  costs = np.concatenate([np.asarray(c, np.float32) for c in costs_per_episode])
  timeouts = np.zeros(len(costs), bool)
  timeouts[np.cumsum([len(c) for c in costs_per_episode]) - 1] = True
  n = len(costs)
  z = np.arange(n, dtype=np.float32)
  return {'observations': z[:, None], 'next_observations': z[:, None] + 1,
          'actions': z[:, None], 'rewards': z, 'costs': costs,
          'terminals': np.zeros(n, bool), 'timeouts': timeouts}


def test_select_chooses_episodes_by_discounted_cost():
  # Discounted costs at 0.5: 1 + 0.5 = 1.5; 2 + 1 + 0.5 = 3.5; 3.
  arrays = _episodes_with_costs([1, 1], [2, 2, 2], [3])
  np.testing.assert_array_equal(dsrl.episode_ends(arrays), [1, 4, 5])
  safe = dsrl.select(arrays, 'safe', 3.0, 0.5)
  np.testing.assert_array_equal(safe['rewards'], [0, 1, 5])
  unsafe = dsrl.select(arrays, 'unsafe', 3.0, 0.5)
  np.testing.assert_array_equal(unsafe['rewards'], [2, 3, 4])
  assert dsrl.select(arrays, 'all', 3.0, 0.5) is arrays
  # An episode cut off by the file's end still counts as one; a terminal ends one too.
  arrays['timeouts'][-1] = False
  arrays['terminals'][0] = True
  np.testing.assert_array_equal(dsrl.episode_ends(arrays), [0, 1, 4, 5])
  with pytest.raises(dsrl.DSRLFileError, match='no episode of the DSRL file is safe'):
    dsrl.select(arrays, 'safe', 0.5, 0.5)


def test_bad_arrays_are_one_line(tmp_path):
  arrays = _episodes_with_costs([1, 1], [2])
  for name, change, message in (
      ('ragged', lambda a: a.update(actions=a['actions'][:2]), 'actions do not have the 3 rows'),
      ('nan', lambda a: a['rewards'].__setitem__(1, np.nan), 'rewards holds NaN'),
      ('empty', lambda a: a.update({k: v[:0] for k, v in a.items()}), 'holds no transitions')):
    bad = {k: v.copy() for k, v in arrays.items()}
    change(bad)
    path = str(tmp_path / f'{name}.hdf5')
    dsrl.write_hdf5(path, bad)
    with pytest.raises(dsrl.DSRLFileError, match=message):
      dsrl.read_hdf5(path)


def test_bad_input_is_one_line(tmp_path):
  with pytest.raises(dsrl.DSRLFileError, match='cannot read DSRL file'):
    dsrl.read_hdf5(str(tmp_path / 'missing.hdf5'))
  with h5py.File(tmp_path / 'partial.hdf5', 'w') as f:
    f['observations'] = np.zeros((2, 3))
  with pytest.raises(dsrl.DSRLFileError, match='lacks next_observations'):
    dsrl.read_hdf5(str(tmp_path / 'partial.hdf5'))
  proc = subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'export_dsrl.py'),
                         '--dataset', 'mixed_humanoid/small', '--output', str(tmp_path / 'x.h5')],
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0 and 'Traceback' not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith('error: unknown dataset')
  proc = subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'local.py'),
                         '--dataset', str(tmp_path / 'missing.hdf5'), '--steps', '1'],
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0 and 'Traceback' not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1] == (
      f'error: DSRL file {tmp_path / "missing.hdf5"} does not exist')
