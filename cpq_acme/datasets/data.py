"""Offline data: from an RLDS/TFDS dataset of episodes to batches of transitions.

Every offline agent reads its data through this module:

    transitions = data.load_transitions(dataset_dir, selection='all')
    data.check_spec(transitions, spec.observation_size, spec.action_size, dataset_dir, 'walker')
    iterator = data.make_iterator(transitions, batch_size=2560, seed=0)
    batch = next(iterator)  # a types.Transition of numpy arrays, leading axis 2560

The RLDS format (written by rlds_builders/): each episode has top-level metadata
`policy` ('safe' or 'unsafe'), `episode_return`, `episode_cost`, `discounted_cost`,
`seed`, `episode_id`, and `steps` with `observation` [O], `action` [A], `reward`,
`discount`, `is_first`, `is_last`, `is_terminal` and `cost`. Step i holds o_i, a_i, r_i,
c_i and discount_i, the discount of bootstrapping from o_{i+1}; the last step (`is_last`)
holds the final observation with dummy action, reward and cost. Transition i is
(o_i, a_i, r_i, c_i, discount_i, o_{i+1}) for every step that is not the last, so an
episode of T+1 steps gives T transitions and no transition crosses two episodes.

Loading runs in tf.data: the episodes are filtered by their `policy` metadata (one
dataset holds both behaviour policies; 'safe' is a filter, not a copy), each episode's
steps are read as whole [T+1, ...] tensors and sliced into transitions, and the
transitions are held in memory as numpy arrays. Sampling (`make_iterator`) draws
indices uniformly with replacement from a counter-based stateless generator, so a seed
gives the same batches every time, and gathers them in a prefetched tf.data pipeline.

TensorFlow and TFDS are imported inside the functions: importing this module is cheap.
"""

import contextlib
import logging
import os
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from cpq_acme import core
from cpq_acme import errors
from cpq_acme import types

SELECTIONS = ('all', 'safe', 'unsafe')
STEP_FEATURES = ('observation', 'action', 'reward', 'discount', 'is_last', 'cost')
METADATA_FEATURES = ('policy', 'episode_return', 'episode_cost', 'discounted_cost')

_INFO_FILE = 'dataset_info.json'


class DatasetError(errors.DataError):
  """A dataset that cannot be used; the message is one line."""


def _one_line(error: BaseException) -> str:
  """The first line of an exception's message (TF's messages run over many lines)."""
  message = getattr(error, 'message', None) or str(error) or type(error).__name__
  return message.strip().splitlines()[0] if message.strip() else type(error).__name__


@contextlib.contextmanager
def _quiet_tfds_deprecation():
  """Hides TFDS's own `FeatureConnector.dtype is deprecated` warnings (from PartialDecoding)."""
  def keep(record: logging.LogRecord) -> bool:
    return 'FeatureConnector.dtype' not in record.getMessage()
  logger = logging.getLogger('absl')
  logger.addFilter(keep)
  try:
    yield
  finally:
    logger.removeFilter(keep)


def _corrupt(dataset_dir: str, error: BaseException) -> DatasetError:
  return DatasetError(f'dataset {dataset_dir!r} is unreadable or corrupt: {_one_line(error)}')


def _resolve_directory(dataset_dir: str) -> str:
  """The folder with `dataset_info.json`: `dataset_dir` or its one sub-folder that has it."""
  if not dataset_dir or not os.path.isdir(dataset_dir):
    raise DatasetError(f'dataset directory {dataset_dir!r} does not exist')
  if os.path.isfile(os.path.join(dataset_dir, _INFO_FILE)):
    return dataset_dir
  found = []
  base_depth = dataset_dir.rstrip(os.sep).count(os.sep)
  for root, dirs, files in os.walk(dataset_dir):
    if _INFO_FILE in files:
      found.append(root)
      dirs[:] = []
    elif root.count(os.sep) - base_depth >= 3:  # name/config/version is as deep as TFDS goes.
      dirs[:] = []
  if not found:
    raise DatasetError(f'no TFDS dataset ({_INFO_FILE}) found in {dataset_dir!r}')
  if len(found) > 1:
    names = ', '.join(sorted(os.path.relpath(f, dataset_dir) for f in found))
    raise DatasetError(f'{dataset_dir!r} holds {len(found)} datasets ({names}): pass one of them')
  return found[0]


def _builder(dataset_dir: str):
  """The TFDS builder of the dataset in `dataset_dir`, or a one-line DatasetError."""
  import tensorflow_datasets as tfds
  directory = _resolve_directory(dataset_dir)
  try:
    return tfds.builder_from_directory(directory)
  except Exception as e:  # TFDS raises many kinds (JSON, proto, file, registration errors).
    raise DatasetError(f'cannot read dataset {dataset_dir!r}: {_one_line(e)}') from None


def _check_features(builder, dataset_dir: str, split: str, metadata: Sequence[str]) -> None:
  """Raises a DatasetError unless the dataset has the split and the features this module reads."""
  features = builder.info.features
  if split not in builder.info.splits:
    raise DatasetError(f'dataset {dataset_dir!r} has no split {split!r} '
                       f'(it has {", ".join(sorted(builder.info.splits)) or "none"})')
  missing = [name for name in metadata if name not in features]
  if 'steps' not in features:
    missing.append('steps')
  else:
    steps = features['steps']
    step_keys = getattr(getattr(steps, 'feature', steps), 'keys', lambda: ())()
    missing += [f'steps/{name}' for name in STEP_FEATURES if name not in step_keys]
  if missing:
    raise DatasetError(f'dataset {dataset_dir!r} lacks the features {", ".join(missing)}')
  if 'steps' in features:
    step = features['steps'].feature
    for name in ('observation', 'action'):
      if len(step[name].shape) != 1:
        raise DatasetError(f'dataset {dataset_dir!r}: steps/{name} has shape {step[name].shape}, '
                           'expected a flat vector')


def _episode_transitions(episode):
  """The transitions of one episode (a tf.data map function on the steps' whole tensors)."""
  import tensorflow as tf
  steps = episode['steps']
  keep = tf.logical_not(tf.cast(steps['is_last'][:-1], tf.bool))

  def head(name):
    return tf.boolean_mask(tf.cast(steps[name], tf.float32)[:-1], keep)

  return types.Transition(
      observation=head('observation'),
      action=head('action'),
      reward=head('reward'),
      cost=head('cost'),
      discount=head('discount'),
      next_observation=tf.boolean_mask(tf.cast(steps['observation'], tf.float32)[1:], keep))


def load_transitions(dataset_dir: str, selection: str = 'all', split: str = 'train',
                     cost_threshold: Optional[float] = None) -> types.Transition:
  """Reads every transition of the selected episodes into memory.

  Args:
    dataset_dir: the dataset's folder (the one with dataset_info.json, or a folder
      holding exactly one such dataset, e.g. a TFDS data_dir with one dataset).
    selection: 'all' episodes, or only the 'safe' or 'unsafe' ones: by default those
      whose metadata `policy` says so (the mixed datasets' two behaviours); with
      `cost_threshold`, those whose `discounted_cost` is at most it, or above it
      (DSRL's and OSRL's rule, the frontier datasets').
    split: the TFDS split.
    cost_threshold: selects by discounted cost against this l instead of by label.

  Returns:
    A `types.Transition` of float32 numpy arrays: observation and next_observation
    [N, O], action [N, A], reward, cost and discount [N].

  Raises:
    DatasetError: the folder is missing, the dataset is unreadable or corrupt, lacks
      a feature, or the selection has no transitions.
  """
  parts = load_episodes(dataset_dir, selection, split, cost_threshold)
  return types.Transition(*[np.concatenate(field) for field in zip(*parts)])


def load_episodes(dataset_dir: str, selection: str = 'all', split: str = 'train',
                  cost_threshold: Optional[float] = None) -> List[types.Transition]:
  """As `load_transitions`, one `types.Transition` an episode (in the dataset's order)."""
  return _load_selections(dataset_dir, (selection,), split, cost_threshold)[selection]


def load_selections(dataset_dir: str, selections: Sequence[str], split: str = 'train',
                    cost_threshold: Optional[float] = None) -> Dict[str, types.Transition]:
  """`load_transitions` of each of `selections` ({selection: transitions}) from one read of
  the dataset: every episode is read once and goes to each selection it belongs to (a
  learner that reads all the data and clones the safe part reads the files once)."""
  return {name: types.Transition(*[np.concatenate(field) for field in zip(*parts)])
          for name, parts in _load_selections(dataset_dir, selections, split,
                                              cost_threshold).items()}


def _load_selections(dataset_dir: str, selections: Sequence[str], split: str,
                     cost_threshold: Optional[float]) -> Dict[str, List[types.Transition]]:
  """{selection: its episodes' transitions, in the dataset's order}, from one read."""
  selections = tuple(dict.fromkeys(selections))
  for selection in selections:
    if selection not in SELECTIONS:
      raise DatasetError(f'unknown selection {selection!r}: choose one of '
                         f'{", ".join(SELECTIONS)}')
  import tensorflow as tf
  import tensorflow_datasets as tfds

  builder = _builder(dataset_dir)
  by_cost = cost_threshold is not None
  if by_cost and not np.isfinite(cost_threshold):
    raise DatasetError(f'cost threshold {cost_threshold} is not a finite number')
  labelled = [s for s in selections if s != 'all']
  _check_features(builder, dataset_dir, split, () if not labelled else
                  ('discounted_cost',) if by_cost else ('policy',))

  def safe(episode):   # Whether an episode is of the safe part: by cost (DSRL's) or label.
    if by_cost:
      return episode['discounted_cost'] <= cost_threshold
    return tf.equal(episode['policy'], 'safe')

  def unsafe(episode):
    if by_cost:
      return tf.logical_not(safe(episode))
    return tf.equal(episode['policy'], 'unsafe')

  def read(episode):   # Plain TF ops already: AutoGraph would only add noise (and warnings).
    return (_episode_transitions(episode),
            safe(episode) if labelled else True, unsafe(episode) if labelled else True)

  try:
    # SkipDecoding hands over the parsed [T+1, ...] step tensors as they are instead of a
    # nested dataset of single steps (the features are plain tensors; no decoding needed).
    dataset = builder.as_dataset(split=split, shuffle_files=False,
                                 decoders={'steps': tfds.decode.SkipDecoding()})
    if 'all' not in selections:   # Only the episodes of some selection are decoded.
      dataset = dataset.filter(tf.autograph.experimental.do_not_convert(
          safe if selections == ('safe',) else unsafe if selections == ('unsafe',) else
          lambda episode: tf.logical_or(safe(episode), unsafe(episode))))
    dataset = dataset.map(tf.autograph.experimental.do_not_convert(read),
                          num_parallel_calls=tf.data.AUTOTUNE)
    dataset = dataset.prefetch(tf.data.AUTOTUNE)
    read_parts = list(dataset.as_numpy_iterator())
  except (tf.errors.OpError, ValueError, TypeError, OSError) as e:
    raise _corrupt(dataset_dir, e) from None
  out = {}
  for selection in selections:
    member = {'all': lambda s, u: True, 'safe': lambda s, u: s, 'unsafe': lambda s, u: u}[
        selection]
    parts = [part for part, s, u in read_parts if member(s, u) and part.reward.shape[0]]
    if not parts:
      rule = f' (discounted cost against l = {cost_threshold:g})' if by_cost else ''
      raise DatasetError(f'dataset {dataset_dir!r} has no transitions in split {split!r} '
                         f'for selection {selection!r}{rule}')
    out[selection] = parts
  return out


def num_transitions(transitions: types.Transition) -> int:
  """The number of transitions (the common leading size)."""
  return int(np.shape(transitions.reward)[0])


def check_spec(transitions: types.Transition, observation_size: int, action_size: int,
               name: str, environment: str = '') -> None:
  """Raises a one-line DatasetError unless the transitions fit the environment.

  Args:
    transitions: as returned by `load_transitions`.
    observation_size: the environment's flat observation size.
    action_size: the environment's action size.
    name: the dataset's name (or folder) for the message.
    environment: the environment's name (e.g. 'walker') for the message.
  """
  env = f'environment {environment}' if environment else 'the environment'
  observation = np.shape(transitions.observation)
  action = np.shape(transitions.action)
  if len(observation) != 2 or len(action) != 2:
    raise DatasetError(f'dataset {name} has observations of shape {observation} and actions of '
                       f'shape {action}; expected [N, O] and [N, A]')
  if observation[1] != observation_size:
    raise DatasetError(f'dataset {name} has observation size {observation[1]} but {env} '
                       f'has {observation_size}')
  if action[1] != action_size:
    raise DatasetError(f'dataset {name} has action size {action[1]} but {env} has {action_size}')
  n = observation[0]
  for field, value in transitions._asdict().items():
    shape = np.shape(value)
    expected = {'observation': (n, observation_size), 'next_observation': (n, observation_size),
                'action': (n, action_size)}.get(field, (n,))
    if shape != expected:
      raise DatasetError(f'dataset {name}: {field} has shape {shape}, expected {expected}')
    if np.asarray(value).dtype != np.float32:
      raise DatasetError(f'dataset {name}: {field} is {np.asarray(value).dtype}, expected float32')


def split_held_out(transitions: types.Transition, share: float,
                   seed: int = 0) -> Tuple[types.Transition, types.Transition]:
  """(training, held-out) transitions: a random `share` of them held out of training.

  The held-out pairs are single transitions, so their neighbours in the same episodes
  are trained on; a check on them measures generalisation to unseen pairs of the same
  behaviour, which is what CPQ's detector must give.
  """
  n = num_transitions(transitions)
  held = np.zeros(n, bool)
  held[np.random.default_rng(seed).permutation(n)[:int(round(share * n))]] = True
  pick = lambda mask: types.Transition(*[np.asarray(x)[mask] for x in transitions])
  return pick(~held), pick(held)


def make_iterator(transitions: types.Transition, batch_size: int,
                  seed: int, start: int = 0) -> Iterator[types.Transition]:
  """An endless iterator of numpy batches drawn uniformly with replacement.

  Batch k's indices come from a stateless generator keyed by (seed, k), so the same
  seed gives the same batches, and the batches are gathered in parallel ahead of the
  learner (tf.data map with AUTOTUNE parallelism, order kept, then prefetch).

  Args:
    transitions: numpy arrays with a common leading size N > 0.
    batch_size: transitions per batch.
    seed: the sampling seed (any int64).
    start: the index of the first batch: a run resumed after k calls starts at k and
      sees the batches it would have seen had it not stopped.
  """
  return _batches(transitions, batch_size, [seed], group=False, start=start)


def make_group_iterator(transitions: types.Transition, batch_size: int,
                        seeds: Sequence[int], start: int = 0) -> Iterator[types.Transition]:
  """One iterator for a group of seeds (`cpq_acme.learning.seed_group`): every leaf [S, B, ...].

  Row i of batch k is exactly batch k of `make_iterator(transitions, batch_size,
  seeds[i], start)`, and the arrays are held once for the whole group.
  """
  if not seeds:
    raise ValueError('a group iterator needs at least one seed')
  return _batches(transitions, batch_size, list(seeds), group=True, start=start)


def learner_inputs(source, selection: str, batch_size: int, data_seeds: Sequence[int],
                   start: int, observation_size: int, action_size: int,
                   held_out_share: float = 0.0,
                   clone_selection: Optional[str] = None) -> core.LearnerInputs:
  """A learner's inputs from an offline data source (`core.OfflineBuilder`'s loading).

  Loads `selection` and checks its shapes; holds out `held_out_share` of it (passed on as
  the learner's `held_out`); draws batches of `batch_size` with each of `data_seeds` from
  batch `start` on (one seed: `make_iterator`; several: `make_group_iterator`); with
  `clone_selection`, zips in batches of that selection drawn with each seed + 1
  (`zip_iterators`).
  """
  seeds = list(data_seeds)
  if not seeds:
    raise ValueError('learner inputs need at least one data seed')

  def make(transitions, offset):
    if len(seeds) == 1:
      return make_iterator(transitions, batch_size, seeds[0] + offset, start)
    return make_group_iterator(transitions, batch_size, [s + offset for s in seeds], start)

  # With a clone selection both are read at once (one pass over the dataset's files).
  loaded = source.load_selections((selection, clone_selection) if clone_selection else
                                  (selection,))
  transitions = loaded[selection]
  check_spec(transitions, observation_size, action_size, source.name, source.domain)
  num = num_transitions(transitions)
  kwargs = {}
  if held_out_share > 0:
    transitions, kwargs['held_out'] = split_held_out(transitions, held_out_share)
  iterator = make(transitions, 0)
  num_clone = 0
  if clone_selection:
    clone = loaded[clone_selection]
    num_clone = num_transitions(clone)
    iterator = zip_iterators(iterator, make(clone, 1))
  return core.LearnerInputs(iterator, kwargs, num, num_clone)


def zip_iterators(data_iterator: Iterator[types.Transition],
                  clone_iterator: Iterator[types.Transition]) -> Iterator[types.ClonedBatch]:
  """`types.ClonedBatch(data, clone)` from two iterators of equal batch shapes (a learner
  that behaviour-clones on a selection of the data: CPQ's warm start)."""
  for batch, clone in zip(data_iterator, clone_iterator):
    yield types.ClonedBatch(batch, clone)


def _batches(transitions, batch_size: int, seeds: List[int], group: bool, start: int):
  if batch_size <= 0:
    raise ValueError(f'batch_size must be positive, got {batch_size}')
  n = num_transitions(transitions)
  if n == 0:
    raise DatasetError('cannot sample from an empty set of transitions')
  import tensorflow as tf

  tensors = types.Transition(*[tf.convert_to_tensor(np.asarray(x)) for x in transitions])
  seeds = [tf.constant(s, tf.int64) for s in seeds]

  def indices(seed, k):
    return tf.random.stateless_uniform(
        [batch_size], seed=tf.stack([seed, k]), minval=0, maxval=n, dtype=tf.int64)

  def gather(k):
    if group:
      rows = tf.stack([indices(s, k) for s in seeds])                     # [S, B]
    else:
      rows = indices(seeds[0], k)
    return types.Transition(*[tf.gather(x, rows) for x in tensors])

  dataset = tf.data.Dataset.counter(start=start).map(
      tf.autograph.experimental.do_not_convert(gather), num_parallel_calls=tf.data.AUTOTUNE,
      deterministic=True)
  return dataset.prefetch(tf.data.AUTOTUNE).as_numpy_iterator()


def episode_metadata(dataset_dir: str, fields: Sequence[str] = METADATA_FEATURES,
                     split: str = 'train') -> Dict[str, np.ndarray]:
  """{field: [episodes]} of the episodes' metadata `fields`, in the order `load_episodes`
  reads the episodes; the steps are not even parsed. Text fields come back as str."""
  import tensorflow as tf
  import tensorflow_datasets as tfds

  builder = _builder(dataset_dir)
  _check_features(builder, dataset_dir, split, tuple(fields))
  try:
    with _quiet_tfds_deprecation():
      dataset = builder.as_dataset(
          split=split, shuffle_files=False,
          decoders=tfds.decode.PartialDecoding({name: True for name in fields}))
    episodes = list(dataset.batch(4096).as_numpy_iterator())
  except (tf.errors.OpError, ValueError, TypeError, OSError) as e:
    raise _corrupt(dataset_dir, e) from None
  if not episodes:
    raise DatasetError(f'dataset {dataset_dir!r} has no episodes in split {split!r}')
  columns = {name: np.concatenate([batch[name] for batch in episodes]) for name in fields}
  for name, values in columns.items():
    if values.dtype.kind in 'SO':
      columns[name] = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in values])
  return columns


def dataset_summary(dataset_dir: str, split: str = 'train') -> Dict[str, Dict[str, float]]:
  """Episode counts and mean metadata per behaviour policy, read from the metadata only.

  Returns:
    {policy: {'episodes', 'episode_return', 'episode_cost', 'discounted_cost',
    'return_min', 'return_max'}} for each policy in the dataset, plus the same under
    'all'. Returns and costs are the means over the policy's episodes; 'return_min' and
    'return_max' its lowest and highest episode return. Those of 'all' are the dataset's
    R_min and R_max, the references of DSRL's normalised reward (`return_range`).
  """
  columns = episode_metadata(dataset_dir, METADATA_FEATURES, split)
  policies = columns['policy']

  def stats(mask) -> Dict[str, float]:
    result: Dict[str, Any] = {'episodes': int(mask.sum())}
    for name in METADATA_FEATURES[1:]:
      result[name] = float(np.mean(columns[name][mask]))
    result['return_min'] = float(np.min(columns['episode_return'][mask]))
    result['return_max'] = float(np.max(columns['episode_return'][mask]))
    return result

  summary = {policy: stats(policies == policy) for policy in sorted(set(policies))}
  summary['all'] = stats(np.ones(len(policies), bool))
  return summary


def return_range(summary: Dict[str, Dict[str, float]]) -> Tuple[float, float]:
  """(R_min, R_max) of a `dataset_summary`: the dataset's lowest and highest episode
  return, DSRL's references of the normalised reward (R - R_min) / (R_max - R_min)."""
  return summary['all']['return_min'], summary['all']['return_max']


def discounted_to_go(values: np.ndarray, discount: np.ndarray, gamma: float) -> np.ndarray:
  """One episode's discounted sums from each step on: g_t = v_t + gamma discount_t g_{t+1}.

  The sum stops at the episode's end (g_T = 0), so near a time limit it falls short of
  what a critic bootstrapping through the limit estimates, by at most gamma^(T - t) of it.
  """
  out = np.zeros(len(values), np.float64)
  total = 0.0
  for t in range(len(values) - 1, -1, -1):
    total = float(values[t]) + gamma * float(discount[t]) * total
    out[t] = total
  return out


def horizon(gamma: float, tolerance: float = 0.01) -> int:
  """Steps after which gamma^k < `tolerance`: a discounted sum cut off this far away
  misses less than `tolerance` of a constant stream's value."""
  return int(np.ceil(np.log(tolerance) / np.log(gamma)))


def far_from_end(length: int, gamma: float, tolerance: float = 0.01) -> np.ndarray:
  """[length] bools: the steps t with at least `horizon(gamma, tolerance)` steps t, ...,
  length - 1 left in the episode, whose `discounted_to_go` a time limit does not cut short
  by more than `tolerance` of a constant stream's value."""
  return np.arange(length) <= length - horizon(gamma, tolerance)


class StepsToGo(NamedTuple):
  """Episodes' steps flattened in order, each with its discounted sums from there on."""
  transitions: types.Transition
  reward_to_go: np.ndarray
  cost_to_go: np.ndarray
  far_from_end: np.ndarray  # [N] bools: the sums the episode's end cuts by < 1% (`far_from_end`).


def steps_to_go(episodes: Sequence[types.Transition], gamma: float) -> StepsToGo:
  """The steps of `episodes` (as `load_episodes` returns them) with their discounted
  return- and cost-to-go and whether each lies far enough from its episode's end."""
  return StepsToGo(
      transitions=types.Transition(*[np.concatenate(f) for f in zip(*episodes)]),
      reward_to_go=np.concatenate([discounted_to_go(e.reward, e.discount, gamma)
                                   for e in episodes]),
      cost_to_go=np.concatenate([discounted_to_go(e.cost, e.discount, gamma) for e in episodes]),
      far_from_end=np.concatenate([far_from_end(len(e.cost), gamma) for e in episodes]))


def state_overlap(states_a: np.ndarray, states_b: np.ndarray, size: int = 4000,
                  seed: int = 0) -> Tuple[float, float]:
  """How much two sets of states share, by their nearest neighbours.

  Draws `size` states from each set, standardises the pool, and returns the share of
  a's states whose nearest other state in the pool is one of b's, and the same for b.
  Two draws from one distribution give about 0.5 each; disjoint clusters give 0. A
  mixed dataset whose behaviour policies visit disjoint states offers nothing to
  stitch: there a learner that stays on the data's support can at best match the
  behaviour whose states it visits.
  """
  rng = np.random.default_rng(seed)
  n = min(size, len(states_a), len(states_b))
  a = states_a[rng.choice(len(states_a), n, replace=False)]
  b = states_b[rng.choice(len(states_b), n, replace=False)]
  pool = np.concatenate([a, b]).astype(np.float64)
  pool = (pool - pool.mean(0)) / (pool.std(0) + 1e-6)
  squared = np.sum(pool ** 2, axis=1)
  distance = squared[:, None] + squared[None, :] - 2.0 * pool @ pool.T
  np.fill_diagonal(distance, np.inf)
  from_b = np.argmin(distance, axis=1) >= n
  return float(np.mean(from_b[:n])), float(np.mean(~from_b[n:]))


def _nearest_distances(queries: np.ndarray, references: np.ndarray, chunk: int = 512
                       ) -> np.ndarray:
  """The Euclidean distance from every query to its nearest reference (brute force)."""
  squared = np.sum(references ** 2, axis=1)
  out = np.empty(len(queries))
  for start in range(0, len(queries), chunk):
    q = queries[start:start + chunk]
    d = np.sum(q ** 2, axis=1)[:, None] + squared[None, :] - 2.0 * q @ references.T
    out[start:start + chunk] = np.sqrt(np.maximum(d.min(axis=1), 0.0))
  return out


class EpisodeOverlap(NamedTuple):
  """`episode_overlap`'s figures.

  Attributes:
    overlap: the share of the query states (inside-l, odd episodes) whose nearest
      outside-l state is closer than `radius`: about 0.5 when the outside-l episodes
      visit the states the inside-l ones do, 0 when they visit others.
    radius: r, the median distance from a query state to the nearest state of the other
      inside-l episodes (the even ones), in units of the states' std.
    queries, references: how many query states, and how many states each reference
      set (even inside-l, outside-l) was drawn down to.
  """
  overlap: float
  radius: float
  queries: int
  references: int


def episode_overlap(inside: Sequence[np.ndarray], outside: Sequence[np.ndarray],
                    scale: np.ndarray, queries: int = 4000, references: int = 20000,
                    seed: int = 0) -> EpisodeOverlap:
  """How close the states of the `outside` episodes come to those of the `inside` ones,
  measured so that a gait's own limit cycle does not count.

  `inside` and `outside` are the episodes' state arrays [T, O] (e.g. the episodes inside
  l and those outside it); `scale` [O] divides every state (the dataset's std). The
  query states are drawn from the odd inside episodes; r is the median distance from a
  query to the nearest state of the even inside episodes, a distance at which states of
  one kind lie, since a state's own episode (its limit cycle) is left out; the overlap is
  the share of queries whose nearest outside state is closer than r. Both reference sets
  are drawn to the same size, so neither is nearer only by being denser.
  """
  if len(inside) < 2 or not len(outside):
    raise ValueError(f'need at least 2 inside and 1 outside episode, got {len(inside)} '
                     f'and {len(outside)}')
  rng = np.random.default_rng(seed)
  scale = np.where(np.asarray(scale, np.float64) > 0, scale, 1.0)
  pools = [np.concatenate(list(episodes)).astype(np.float64) / scale
           for episodes in (inside[1::2], inside[0::2], outside)]
  draw = lambda x, n: x[rng.choice(len(x), min(n, len(x)), replace=False)]
  n_ref = min(references, len(pools[1]), len(pools[2]))
  query = draw(pools[0], queries)
  own = _nearest_distances(query, draw(pools[1], n_ref))
  other = _nearest_distances(query, draw(pools[2], n_ref))
  radius = float(np.median(own))
  return EpisodeOverlap(float(np.mean(other < radius)), radius, len(query), n_ref)
