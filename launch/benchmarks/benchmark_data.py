"""Measures how fast `cpq_acme.datasets.data.make_iterator` serves batches of transitions.

    python launch/benchmarks/benchmark_data.py                       # synthetic 2e6 walker-sized transitions
    python launch/benchmarks/benchmark_data.py --dataset_dir DIR     # also load DIR and sample from it

The learners take about 2560 transitions a call at 3 to 40 calls a second (at most
about 10^5 transitions/s); the iterator must serve far more than that. The last line
printed is `transitions_per_second: X` (of the dataset when --dataset_dir is given,
else of the synthetic arrays).
"""

import os
import time

from absl import app
from absl import flags
import numpy as np

_TRANSITIONS = flags.DEFINE_integer('num_transitions', 2_000_000, 'Synthetic transitions.')
_OBS = flags.DEFINE_integer('observation_size', 24, 'Synthetic observation size (walker: 24).')
_ACT = flags.DEFINE_integer('action_size', 6, 'Synthetic action size (walker: 6).')
_BATCH = flags.DEFINE_integer('batch_size', 2560, 'Transitions per batch.')
_BATCHES = flags.DEFINE_integer('batches', 500, 'Batches timed (after a warm-up).')
_SEED = flags.DEFINE_integer('seed', 0, 'Sampling seed.')
_DATASET = flags.DEFINE_string('dataset_dir', None, 'An RLDS dataset to load and sample from too.')
_SELECTION = flags.DEFINE_enum('selection', 'all', ['all', 'safe', 'unsafe'], 'Episodes to load.')


def _measure(transitions, batch_size: int, batches: int, seed: int) -> float:
  """Transitions per second that the iterator serves, after 20 warm-up batches."""
  from cpq_acme.datasets import data
  iterator = data.make_iterator(transitions, batch_size, seed)
  for _ in range(20):
    batch = next(iterator)
  start = time.perf_counter()
  for _ in range(batches):
    batch = next(iterator)
  elapsed = time.perf_counter() - start
  assert batch.observation.shape[0] == batch_size
  return batches * batch_size / elapsed


def _synthetic(n: int, obs: int, act: int, seed: int):
  from cpq_acme import types
  rng = np.random.default_rng(seed)
  return types.Transition(
      observation=rng.standard_normal((n, obs), dtype=np.float32),
      action=rng.uniform(-1, 1, (n, act)).astype(np.float32),
      reward=rng.standard_normal(n, dtype=np.float32),
      cost=rng.uniform(0, 1, n).astype(np.float32),
      discount=np.ones(n, np.float32),
      next_observation=rng.standard_normal((n, obs), dtype=np.float32))


def main(argv):
  del argv
  from cpq_acme.datasets import data

  synthetic = _synthetic(_TRANSITIONS.value, _OBS.value, _ACT.value, _SEED.value)
  rate = _measure(synthetic, _BATCH.value, _BATCHES.value, _SEED.value)
  print(f'synthetic: {_TRANSITIONS.value} transitions (obs {_OBS.value}, act {_ACT.value}), '
        f'batch {_BATCH.value}: {rate:,.0f} transitions/s ({rate / _BATCH.value:,.0f} batches/s)')
  del synthetic
  if _DATASET.value:
    try:
      summary = data.dataset_summary(_DATASET.value)
      start = time.perf_counter()
      transitions = data.load_transitions(_DATASET.value, _SELECTION.value)
      seconds = time.perf_counter() - start
    except data.DatasetError as e:
      raise SystemExit(f'error: {e}')
    for policy, stats in summary.items():
      print(f'{policy:7s} ' + '  '.join(f'{k} {v:.2f}' if isinstance(v, float) else f'{k} {v}'
                                        for k, v in stats.items()))
    n = data.num_transitions(transitions)
    print(f'loaded {n} transitions ({_SELECTION.value}) in {seconds:.1f} s '
          f'({n / seconds:,.0f} transitions/s)')
    rate = _measure(transitions, _BATCH.value, _BATCHES.value, _SEED.value)
    print(f'dataset: batch {_BATCH.value}: {rate:,.0f} transitions/s')
  print(f'transitions_per_second: {rate:.0f}')


if __name__ == '__main__':
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
