"""Interchange with DSRL (Liu et al. 2023, "Datasets and benchmarks for offline safe RL").

DSRL and the code built on it (OSRL, FISOR, ...) read a dataset as flat arrays in one HDF5
file, D4RL's layout plus costs:

    observations [N, O], next_observations [N, O], actions [N, A]   float32
    rewards [N], costs [N]                                           float32
    terminals [N], timeouts [N]                                      bool

where transition i is (o_i, a_i, r_i, c_i, o_{i+1}), `terminals` marks transitions whose
next state is terminal (no bootstrapping) and `timeouts` those that end an episode by its
time limit; an episode is the run of transitions up to the first terminal or timeout.

`to_arrays` turns the RLDS episodes of our datasets into that layout and `write_hdf5`
writes it; `read_hdf5` reads such a file back and `to_transitions` makes our
`types.Transition` of it (the import direction: DSRL data for our learners).
"""

from typing import Dict, List

import numpy as np

from cpq_acme import types

KEYS = ('observations', 'next_observations', 'actions', 'rewards', 'costs', 'terminals',
        'timeouts')


class DSRLFileError(ValueError):
  """A DSRL file is missing, unreadable or lacks a key (one-line message)."""


def to_arrays(episodes: List[types.Transition]) -> Dict[str, np.ndarray]:
  """DSRL's arrays of episodes (`data.load_episodes`), in their order.

  An episode's transitions with discount 0 are terminals; its last transition, if not
  terminal, is a timeout (our episodes end by time limit only).
  """
  if not episodes:
    raise ValueError('no episodes to convert')
  terminals, timeouts = [], []
  for episode in episodes:
    terminal = np.asarray(episode.discount) == 0.0
    timeout = np.zeros_like(terminal)
    timeout[-1] = not terminal[-1]
    terminals.append(terminal)
    timeouts.append(timeout)
  cat = lambda name: np.concatenate([np.asarray(getattr(e, name), np.float32) for e in episodes])
  return {'observations': cat('observation'), 'next_observations': cat('next_observation'),
          'actions': cat('action'), 'rewards': cat('reward'), 'costs': cat('cost'),
          'terminals': np.concatenate(terminals), 'timeouts': np.concatenate(timeouts)}


def write_hdf5(path: str, arrays: Dict[str, np.ndarray], attributes: Dict[str, str] = None) -> None:
  """Writes the arrays (and string attributes, e.g. where they came from) to `path`."""
  import h5py
  import os
  tmp = path + '.tmp'
  with h5py.File(tmp, 'w') as f:
    for key in KEYS:
      f.create_dataset(key, data=arrays[key], compression='gzip', compression_opts=1)
    for name, value in (attributes or {}).items():
      f.attrs[name] = str(value)
  os.replace(tmp, path)


def read_hdf5(path: str) -> Dict[str, np.ndarray]:
  """DSRL's arrays from an HDF5 file (ours or DSRL's own)."""
  import h5py
  try:
    with h5py.File(path, 'r') as f:
      missing = [k for k in KEYS if k not in f]
      if missing:
        raise DSRLFileError(f'DSRL file {path} lacks {", ".join(missing)}')
      return {k: np.asarray(f[k]) for k in KEYS}
  except OSError as e:
    raise DSRLFileError(f'cannot read DSRL file {path}: {" ".join(str(e).split())}') from None


def to_transitions(arrays: Dict[str, np.ndarray]) -> types.Transition:
  """Our `types.Transition` (float32) of DSRL arrays: discount 0 at terminals, else 1."""
  f32 = lambda x: np.asarray(x, np.float32)
  return types.Transition(
      observation=f32(arrays['observations']), action=f32(arrays['actions']),
      reward=f32(arrays['rewards']), cost=f32(arrays['costs']),
      discount=f32(1.0 - np.asarray(arrays['terminals'], np.float32)),
      next_observation=f32(arrays['next_observations']))
