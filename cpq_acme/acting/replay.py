"""Reverb replay for transitions: the server's table and the learner's tf.data iterator.

A transition is stored as one packed float32 vector (`TransitionLayout`): observation,
action, reward, cost, discount, next observation, in that order. One column instead of
six makes an item one chunk reference, which is what a Reverb insert and a Reverb sample
cost: measured here (hopper sizes, `launch/benchmarks/benchmark_online.py`), packing took inserts
from 3.8k to 16k items/s and sampling from 23k to over 100k transitions/s. Unpacking is
a slice of the batch.
"""

import dataclasses
from typing import Iterator

import numpy as np

from cpq_acme import types

TABLE = 'transitions'
COLUMN = 'transition'


@dataclasses.dataclass(frozen=True)
class TransitionLayout:
  """Where each field of a `types.Transition` lies in the packed vector."""
  observation_size: int
  action_size: int

  @property
  def size(self) -> int:
    return 2 * self.observation_size + self.action_size + 3

  def _slices(self):
    o, a = self.observation_size, self.action_size
    return types.Transition(
        observation=slice(0, o), action=slice(o, o + a), reward=o + a, cost=o + a + 1,
        discount=o + a + 2, next_observation=slice(o + a + 3, 2 * o + a + 3))

  def pack(self, transition: types.Transition) -> np.ndarray:
    """[..., size] float32 from a (batched) transition of numpy arrays."""
    parts = [np.asarray(f, np.float32) for f in transition]
    lead = np.shape(parts[0])[:-1]
    parts = [p if p.shape != lead else p[..., None] for p in parts]
    return np.concatenate([np.broadcast_to(p, lead + p.shape[len(lead):]) for p in parts], axis=-1)

  def unpack(self, packed) -> types.Transition:
    """The transition of a packed [..., size] array (numpy or tf), fields sliced out."""
    return types.Transition(*[packed[..., s] for s in self._slices()])


def transition_signature(layout: TransitionLayout):
  """The table signature: one float32 column of `layout.size`."""
  import tensorflow as tf
  return {COLUMN: tf.TensorSpec((layout.size,), tf.float32)}


def make_server(observation_size: int, action_size: int, max_size: int,
                min_size: int = 1, port=None, checkpointer=None):
  """A Reverb server on localhost with one uniform, FIFO-evicted transition table.

  With a `checkpointer` the table is restored from its latest checkpoint on start.
  """
  import reverb
  table = reverb.Table(
      name=TABLE,
      sampler=reverb.selectors.Uniform(),
      remover=reverb.selectors.Fifo(),
      max_size=max_size,
      rate_limiter=reverb.rate_limiters.MinSize(min_size),
      signature=transition_signature(TransitionLayout(observation_size, action_size)),
      max_times_sampled=0)
  return reverb.Server([table], port=port, checkpointer=checkpointer)


def make_dataset_iterator(server_address: str, batch_size: int, layout: TransitionLayout,
                          prefetch: int = 4, num_parallel: int = 2
                          ) -> Iterator[types.Transition]:
  """An iterator of numpy `types.Transition` batches sampled uniformly from Reverb.

  `num_parallel` Reverb datasets (each with its own sampler stream) are interleaved, so
  batches are gathered side by side; each batch is unpacked with one slice a field.
  """
  import reverb
  import tensorflow as tf

  @tf.autograph.experimental.do_not_convert
  def one_stream(_):
    dataset = reverb.TrajectoryDataset.from_table_signature(
        server_address=server_address, table=TABLE,
        max_in_flight_samples_per_worker=2 * batch_size)
    # Batch first, then select the column: a map per element costs 3x the sampling.
    return dataset.batch(batch_size, drop_remainder=True)

  if num_parallel > 1:
    dataset = tf.data.Dataset.range(num_parallel).interleave(
        one_stream, cycle_length=num_parallel, num_parallel_calls=num_parallel,
        deterministic=False)
  else:
    dataset = one_stream(0)
  unpack = tf.autograph.experimental.do_not_convert(
      lambda sample: layout.unpack(sample.data[COLUMN]))
  dataset = dataset.map(unpack).prefetch(prefetch)
  return dataset.as_numpy_iterator()
