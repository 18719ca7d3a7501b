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
`types.Transition` of it (the import direction: DSRL data for our learners, e.g.
`launch/local.py --dataset walker.hdf5`). DSRL files carry no behaviour-policy labels, so
`select` picks the 'safe' or 'unsafe' episodes as OSRL's BC-Safe does, by their cost
against the limit: here the discounted episode cost against l, this suite's constraint.
"""

from typing import Dict, List

import numpy as np

from cpq_acme import errors
from cpq_acme.datasets import data
from cpq_acme import types

KEYS = ('observations', 'next_observations', 'actions', 'rewards', 'costs', 'terminals',
        'timeouts')


class DSRLFileError(errors.DataError):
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
      arrays = {k: np.asarray(f[k]) for k in KEYS}
  except OSError as e:
    raise DSRLFileError(f'cannot read DSRL file {path}: {" ".join(str(e).split())}') from None
  _check_arrays(path, arrays)
  return arrays


def _check_arrays(path: str, arrays: Dict[str, np.ndarray]) -> None:
  """One-line errors for arrays that cannot be transitions: ragged, empty or not finite."""
  n = len(arrays['rewards'])
  if n == 0:
    raise DSRLFileError(f'DSRL file {path} holds no transitions')
  ragged = [k for k in KEYS if len(arrays[k]) != n]
  if ragged:
    raise DSRLFileError(f'DSRL file {path}: {", ".join(ragged)} do not have the {n} rows '
                        'of rewards')
  for key in KEYS[:5]:
    if not np.all(np.isfinite(arrays[key])):
      raise DSRLFileError(f'DSRL file {path}: {key} holds NaN or infinite values')


def episode_ends(arrays: Dict[str, np.ndarray]) -> np.ndarray:
  """Index of each episode's last transition: a terminal, a timeout, or the file's end."""
  ends = np.asarray(arrays['terminals'], bool) | np.asarray(arrays['timeouts'], bool)
  ends[-1] = True  # A file that stops mid-episode: its tail is an episode of its own.
  return np.flatnonzero(ends)


def select(arrays: Dict[str, np.ndarray], selection: str, cost_threshold: float,
           discount: float) -> Dict[str, np.ndarray]:
  """The arrays of the episodes whose discounted cost sum_t discount^t c_t is at most
  `cost_threshold` ('safe'), above it ('unsafe'), or all of them ('all')."""
  if selection not in data.SELECTIONS:
    raise ValueError(f'unknown selection {selection!r}: choose one of '
                     f'{", ".join(data.SELECTIONS)}')
  if selection == 'all':
    return arrays
  ends = episode_ends(arrays)
  starts = np.concatenate([[0], ends[:-1] + 1])
  episode = np.repeat(np.arange(len(ends)), ends - starts + 1)  # Episode of each row.
  step = np.arange(len(episode)) - starts[episode]                # Its step in the episode.
  costs = np.asarray(arrays['costs'], np.float64) * discount ** step
  discounted = np.bincount(episode, weights=costs, minlength=len(ends))
  safe = discounted <= cost_threshold
  keep = (safe if selection == 'safe' else ~safe)[episode]
  if not keep.any():
    raise DSRLFileError(f'no episode of the DSRL file is {selection} (discounted cost '
                        f'{"at most" if selection == "safe" else "above"} {cost_threshold:g}; '
                        f'the episodes\' range {discounted.min():.1f} to {discounted.max():.1f})')
  return {k: np.asarray(v)[keep] for k, v in arrays.items()}


def to_transitions(arrays: Dict[str, np.ndarray]) -> types.Transition:
  """Our `types.Transition` (float32) of DSRL arrays: discount 0 at terminals, else 1."""
  f32 = lambda x: np.asarray(x, np.float32)
  return types.Transition(
      observation=f32(arrays['observations']), action=f32(arrays['actions']),
      reward=f32(arrays['rewards']), cost=f32(arrays['costs']),
      discount=f32(1.0 - np.asarray(arrays['terminals'], np.float32)),
      next_observation=f32(arrays['next_observations']))
