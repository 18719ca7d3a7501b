"""Several seeds of one learner trained together in one process, the seed a batch axis.

On this CPU one learner update is a chain of matmuls too small for XLA's intra-op
threads to help (one seed: 38.1 updates/s with two threads, 36.8 with one), so a
single-seed run uses about one core. A group vmaps its seeds into one call (each matmul
N times larger: 1.24x the single seed's rate on one core) and splits them into
`num_threads` parts, each part's vmapped call run from its own host thread, so both
cores work (figures in results/benchmark_learners.md).

    learners = [builder.make_learner(None, key_i) for key_i in keys]   # one per seed
    group = SeedGroup(learners, data.make_group_iterator(transitions, batch, seeds))
    metrics = group.step()               # every leaf [N, ...]: seed i's figures at [i]
    group.member(i).get_variables(['policy'])   # seed i as an ordinary learner

The members are ordinary single-seed learners: they keep the host-side schedule (the
phase of a two-phase learner), their `plan()` gives the pure functions of the next call,
and `member(i)` is learner i holding seed i's slice of the group state, so its
`save()`, `restore()` and `get_variables()` are exactly those of a single-seed run. All
members step in lock-step: their schedules are host counters advanced together. A
member leaves the group with `remove(i)` (a seed whose loss became NaN) and the others
go on, recompiled for the smaller group.

A single-seed run uses `SingleLearner`, the same interface around one learner's own
`step()`, so it runs the program it always ran.
"""

import concurrent.futures
from typing import Dict, Iterator, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cpq_acme import errors
from cpq_acme.learning import learning_utils


class LockstepError(errors.ConfigError):
  """The learners cannot be trained as one group."""


def stack_trees(trees: Sequence):
  """[tree_0, ..., tree_{N-1}] -> one tree whose leaves have a leading [N] axis."""
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def tree_slice(tree, i):
  """Member i (or the members of an index array) of a tree with a leading group axis."""
  return jax.tree_util.tree_map(lambda x: x[i], tree)


def stack_group_batches(batch, num: int):
  """A group batch [N, num * B, ...] -> [N, num, B, ...] for vmapped scanned updates."""
  return jax.tree_util.tree_map(
      lambda x: np.reshape(x, (np.shape(x)[0], num, -1) + np.shape(x)[2:]), batch)


def concat_trees(trees: Sequence):
  """Trees with leading axes [N_1], [N_2], ... -> one tree with [N_1 + N_2 + ...]."""
  if len(trees) == 1:
    return trees[0]
  return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *trees)


class SeedGroup:
  """N single-seed `ScannedLearner`s trained together, vmapped, one call per part a step.

  Args:
    learners: one learner per seed, of one class and config (their own iterators are not
      used; pass None).
    iterator: yields group batches, every leaf [N, updates_per_call * batch_size, ...],
      seed i's batch at [i] (`cpq_acme.datasets.data.make_group_iterator`).
    num_threads: the seeds are split into this many parts (at most N), each a vmapped
      call of its own, run concurrently from host threads. XLA's intra-op threads should
      then be off (`--xla_cpu_multi_thread_eigen=false`), so that each part holds a core.
  """

  def __init__(self, learners: Sequence[learning_utils.ScannedLearner], iterator: Iterator,
               num_threads: int = 1):
    if not learners:
      raise LockstepError('a seed group needs at least one learner')
    kinds = {type(m) for m in learners}
    if len(kinds) > 1:
      raise LockstepError('a seed group holds one kind of learner, got '
                          f'{sorted(k.__name__ for k in kinds)}')
    problem = learners[0].lockstep_problem()
    if problem is not None and len(learners) > 1:
      raise LockstepError(problem)
    if num_threads < 1:
      raise ValueError(f'num_threads must be at least 1, got {num_threads}')
    self._members: List[learning_utils.ScannedLearner] = list(learners)
    self._iterator = iterator
    self._rows = list(range(len(learners)))  # Member i's row in the iterator's batches.
    self._num_rows = len(learners)
    self._num_threads = num_threads
    self._pool = None
    self._compiled: Dict[tuple, object] = {}
    self._parts: List[List[int]] = []  # Member indices of each part.
    self._states: List = []            # Each part's members' states, stacked.
    self._synced = set()  # Members whose own state is their current slice of the group's.
    self._restack()

  def __len__(self) -> int:
    return len(self._members)

  @property
  def updates_per_call(self) -> int:
    return self._members[0].updates_per_call

  @property
  def state(self):
    """The group's training state: the members' states stacked on a leading [N] axis."""
    return concat_trees(self._states) if self._states else None

  def _restack(self) -> None:
    """Takes the members' own states as the group's, split into parts."""
    n = len(self._members)
    parts = min(self._num_threads, n)
    bounds = [round(k * n / parts) for k in range(parts + 1)] if n else [0]
    self._parts = [list(range(a, b)) for a, b in zip(bounds[:-1], bounds[1:])]
    self._states = [stack_trees([self._members[i].state for i in part]) for part in self._parts]
    self._synced = set(range(n))
    if len(self._parts) > 1 and self._pool is None:
      self._pool = concurrent.futures.ThreadPoolExecutor(self._num_threads)

  def _locate(self, i: int):
    for p, part in enumerate(self._parts):
      if i in part:
        return p, part.index(i)
    raise IndexError(i)

  def _group_fn(self, fn, size: int):
    """jit(vmap(fn)) for `size` members, cached per function and size."""
    key = (id(fn), size)
    if key not in self._compiled:
      self._compiled[key] = (fn, jax.jit(jax.vmap(fn)))  # Holding fn keeps its id unique.
    return self._compiled[key][1]

  def _run_part(self, plan, p: int, batches):
    size = len(self._parts[p])
    state = self._states[p]
    if plan.update is None:
      return state, self._group_fn(plan.idle, size)(state)
    state, metrics = self._group_fn(plan.update, size)(state, batches)
    if plan.after is not None:
      state = self._group_fn(plan.after, size)(state)
    if len(self._parts) > 1:  # Hold this thread until the part's call is done.
      jax.block_until_ready((state, metrics))
    return state, metrics

  def step(self):
    """One call of every member's current plan; metrics with a leading [N] axis."""
    if self._members[0].pending_check():  # Each member checks its own slice of the state.
      for i in range(len(self._members)):
        try:
          self.member(i).run_check()
        except Exception as e:  # The group stops: say which member failed.
          raise type(e)(f'member {i} of the seed group: {e}') from None
    plan = self._members[0].plan()
    batches = None
    if plan.update is not None:
      batches = stack_group_batches(self._next_batches(), self.updates_per_call)
    part_batches = [None if batches is None else
                    (batches if len(self._parts) == 1 else tree_slice(batches, np.asarray(part)))
                    for part in self._parts]
    if len(self._parts) == 1:
      results = [self._run_part(plan, 0, part_batches[0])]
    else:
      results = list(self._pool.map(lambda p: self._run_part(plan, p, part_batches[p]),
                                    range(len(self._parts))))
    self._states = [state for state, _ in results]
    if plan.update is not None:
      self._synced = set()
      for member in self._members:
        member._after_step()  # pylint: disable=protected-access
    if len(results) == 1:
      return results[0][1]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *[m for _, m in results])

  def member(self, i: int) -> learning_utils.ScannedLearner:
    """Learner i holding seed i's current state (for save, get_variables, restore)."""
    if i not in self._synced:
      p, j = self._locate(i)
      self._members[i].set_state(tree_slice(self._states[p], j))
      self._synced.add(i)
    return self._members[i]

  def restore(self, i: int, state) -> None:
    """Seed i continues from `state` (its learner's `save()`)."""
    for j in range(len(self._members)):
      self.member(j)
    self._members[i].restore(state)
    self._restack()

  def remove(self, i: int) -> None:
    """Seed i leaves the group; the others go on (their rows of the iterator's batches)."""
    for j in range(len(self._members)):
      self.member(j)
    del self._members[i]
    del self._rows[i]
    self._restack()

  def _next_batches(self):
    """The iterator's next group batch, cut to the members still in the group."""
    batches = next(self._iterator)
    if len(self._rows) == self._num_rows:
      return batches
    rows = np.asarray(self._rows)
    return jax.tree_util.tree_map(lambda x: np.take(x, rows, axis=0), batches)


class SingleLearner:
  """One learner behind `SeedGroup`'s interface (metrics get a leading axis of 1)."""

  def __init__(self, learner):
    self._learners = [learner]

  def __len__(self) -> int:
    return len(self._learners)

  @property
  def updates_per_call(self) -> int:
    return self._learners[0].updates_per_call

  def step(self):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], self._learners[0].step())

  def member(self, i: int):
    return self._learners[i]

  def restore(self, i: int, state) -> None:
    self._learners[i].restore(state)

  def remove(self, i: int) -> None:
    del self._learners[i]
