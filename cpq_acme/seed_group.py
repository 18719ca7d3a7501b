"""Several seeds of one learner trained as one jitted program, the seed a leading batch axis.

On this CPU one learner update is a chain of small matmuls that leaves much of the two
cores idle; N seeds vmapped into one call make each matmul N times larger and cost
well under N single-seed calls (figures in results/benchmark_learners.md).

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

from typing import Dict, Iterator, List, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cpq_acme import learning_utils


STRATEGIES = ('vmap', 'unrolled')


class LockstepError(ValueError):
  """The learners cannot be trained as one group."""


def stack_trees(trees: Sequence):
  """[tree_0, ..., tree_{N-1}] -> one tree whose leaves have a leading [N] axis."""
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def tree_slice(tree, i: int):
  """Member i of a tree with a leading group axis."""
  return jax.tree_util.tree_map(lambda x: x[i], tree)


def _unrolled(fn, num: int):
  """fn applied to each of `num` members of its arguments' leading axis, in one program."""

  def group_fn(*args):
    return stack_trees([fn(*(tree_slice(a, i) for a in args)) for i in range(num)])

  return group_fn


def stack_group_batches(batch, num: int):
  """A group batch [N, num * B, ...] -> [N, num, B, ...] for vmapped scanned updates."""
  return jax.tree_util.tree_map(
      lambda x: np.reshape(x, (np.shape(x)[0], num, -1) + np.shape(x)[2:]), batch)


class SeedGroup:
  """N single-seed `ScannedLearner`s trained in one vmapped call per step.

  Args:
    learners: one learner per seed, of one class and config (their own iterators are not
      used; pass None).
    iterator: yields group batches, every leaf [N, updates_per_call * batch_size, ...],
      seed i's batch at [i] (`cpq_acme.data.make_group_iterator`).
    strategy: 'vmap' (one batched program: each matmul of the update N times larger) or
      'unrolled' (the N single-seed updates side by side in one program, which XLA may
      run concurrently).
  """

  def __init__(self, learners: Sequence[learning_utils.ScannedLearner], iterator: Iterator,
               strategy: str = 'vmap'):
    if strategy not in STRATEGIES:
      raise ValueError(f'unknown strategy {strategy!r}: one of {STRATEGIES}')
    self._strategy = strategy
    if not learners:
      raise LockstepError('a seed group needs at least one learner')
    kinds = {type(m) for m in learners}
    if len(kinds) > 1:
      raise LockstepError(f'a seed group holds one kind of learner, got {sorted(k.__name__ for k in kinds)}')
    problem = learners[0].lockstep_problem()
    if problem is not None and len(learners) > 1:
      raise LockstepError(problem)
    self._members: List[learning_utils.ScannedLearner] = list(learners)
    self._iterator = iterator
    self._rows = list(range(len(learners)))  # Member i's row in the iterator's batches.
    self._num_rows = len(learners)
    self._vmapped: Dict[int, object] = {}
    self._state = None    # The members' states stacked on a leading [N] axis.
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
    return self._state

  def _restack(self) -> None:
    """Takes the members' own states as the group's."""
    self._state = stack_trees([m.state for m in self._members]) if self._members else None
    self._synced = set(range(len(self._members)))

  def _group_fn(self, fn):
    """fn over the group axis in one jitted call, cached per function and group size."""
    key = (id(fn), len(self._members))
    if key not in self._vmapped:
      if self._strategy == 'vmap':
        group_fn = jax.vmap(fn)
      else:
        group_fn = _unrolled(fn, len(self._members))
      self._vmapped[key] = (fn, jax.jit(group_fn))  # Holding fn keeps its id unique.
    return self._vmapped[key][1]

  def step(self):
    """One call of every member's current plan; metrics with a leading [N] axis."""
    plan = self._members[0].plan()
    if plan.update is None:
      return self._group_fn(plan.idle)(self._state)
    batches = stack_group_batches(self._next_batches(), self.updates_per_call)
    self._state, metrics = self._group_fn(plan.update)(self._state, batches)
    if plan.after is not None:
      self._state = self._group_fn(plan.after)(self._state)
    self._synced = set()
    for member in self._members:
      member._after_step()  # pylint: disable=protected-access
    return metrics

  def member(self, i: int) -> learning_utils.ScannedLearner:
    """Learner i holding seed i's current state (for save, get_variables, restore)."""
    if i not in self._synced:
      self._members[i].set_state(tree_slice(self._state, i))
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
