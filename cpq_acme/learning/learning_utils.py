"""What every learner uses: scanned jitted updates, batch reshaping, the optimiser set and
the gradient step, parameter and state initialisation, and the ScannedLearner base class."""

import contextlib
import threading
from typing import Any, Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cpq_acme import core


def make_scanned_update(update_step: Callable, donate: bool = False) -> Callable:
  """jit(state, batches) running `update_step` over the leading axis of `batches` with lax.scan.

  `update_step(state, batch) -> (state, metrics)`. The returned metrics are those of
  the last update (device arrays: reading them is the caller's host sync).

  The state is not donated by default: on jax 0.4.34's CPU client a call with donated
  arguments runs synchronously (its dispatch returned after 39 ms, the whole call; the
  same call without donation returned in 0.5 ms), so donation would stop the host
  (acting, sampling the next batch) from working while the update computes. The
  states are a few MB, so the extra buffers cost nothing that matters.
  """

  def run(state, batches):
    state, metrics = jax.lax.scan(update_step, state, batches)
    return state, jax.tree_util.tree_map(lambda m: m[-1], metrics)

  return jax.jit(run, donate_argnums=(0,) if donate else ())


def stack_batches(batch, num: int):
  """Reshapes a batch of num * B transitions into [num, B, ...] for a scanned update."""
  return jax.tree_util.tree_map(lambda x: np.reshape(x, (num, -1) + np.shape(x)[1:]), batch)


class Optimizers(NamedTuple):
  """A learner's optax optimisers, one per parameter set it trains; None where it has none.

  Attributes:
    actor: the actor's (a policy, or BCQ's perturbation network xi).
    critic: every reward and cost critic's.
    cvae: the CVAE's.
    fqe: Fitted Q Evaluation's network's (CBPL).
    temperature: SAC's entropy temperature's.
    value: the in-sample state-value networks' (CAPS' IQL expectile values).
  """
  actor: Optional[optax.GradientTransformation] = None
  critic: Optional[optax.GradientTransformation] = None
  cvae: Optional[optax.GradientTransformation] = None
  fqe: Optional[optax.GradientTransformation] = None
  temperature: Optional[optax.GradientTransformation] = None
  value: Optional[optax.GradientTransformation] = None


def adam_optimizers(**learning_rates) -> Optimizers:
  """`Optimizers` of Adam at the given step sizes (a float or an optax schedule), e.g.
  adam_optimizers(actor=1e-3, critic=3e-4)."""
  return Optimizers(**{name: optax.adam(rate) for name, rate in learning_rates.items()})


def apply_gradients(optimizer: optax.GradientTransformation, grads, opt_state, params):
  """One optimiser step; returns (params, opt_state)."""
  updates, opt_state = optimizer.update(grads, opt_state, params)
  return optax.apply_updates(params, updates), opt_state


def gradient_step(loss_fn: Callable, params, opt_state, optimizer: optax.GradientTransformation,
                  *args, has_aux: bool = False):
  """One optimiser step on `loss_fn(params, *args)`, differentiated in `params`.

  Args:
    loss_fn: (params, *args) -> loss, or (loss, aux) with `has_aux`.
    params: the parameters to update.
    opt_state: their optimiser state.
    optimizer: the optax transformation.
    *args: the loss's other arguments (not differentiated).
    has_aux: whether `loss_fn` returns (loss, aux), as in `jax.value_and_grad`.

  Returns:
    (new params, new opt_state, value): value is what `loss_fn` returned at the old
    params, i.e. the loss, or (loss, aux) with `has_aux`.
  """
  value, grads = jax.value_and_grad(loss_fn, has_aux=has_aux)(params, *args)
  params, opt_state = apply_gradients(optimizer, grads, opt_state, params)
  return params, opt_state, value


def init_params(key, observation_size: int, action_size: int, *inits: Callable):
  """Initialises networks with keys split from `key` in order; the last key is kept.

  Args:
    key: the PRNG key; `jax.random.split(key, len(inits) + 1)` gives one key per network
      and, last, the key the caller keeps.
    observation_size: O.
    action_size: A.
    *inits: each init(key, obs [1, O], action [1, A]) -> params, with zero inputs.

  Returns:
    (list of the params in the order of `inits`, the remaining key).
  """
  *keys, key = jax.random.split(key, len(inits) + 1)
  obs = jnp.zeros((1, observation_size), jnp.float32)
  act = jnp.zeros((1, action_size), jnp.float32)
  return [init(k, obs, act) for k, init in zip(keys, inits)], key


_PLACEHOLDERS = threading.local()


@contextlib.contextmanager
def placeholder_states():
  """Learners made inside take zeros of the right shapes and dtypes for their first state
  (`jit_init_state`), which costs a trace and no compilation: for a learner whose state is
  restored at once (`cpq_acme.agents.saved_runs.load`). Its parameters are not an
  initialisation: it must not train before a `restore`."""
  before = getattr(_PLACEHOLDERS, 'on', False)
  _PLACEHOLDERS.on = True
  try:
    yield
  finally:
    _PLACEHOLDERS.on = before


def jit_init_state(init_state: Callable, networks, config, observation_size: int,
                   action_size: int, key):
  """`init_state(networks, config, observation_size, action_size, key)` as one jitted call.

  Every offline learner makes its first training state so: one call is far faster than
  initialising op by op. Inside `placeholder_states()`, zeros of the state's shapes.
  """
  make = lambda k: init_state(networks, config, observation_size, action_size, k)
  if getattr(_PLACEHOLDERS, 'on', False):
    return jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(make, key))
  return jax.jit(make)(key)


def all_finite(metrics) -> bool:
  """Whether every metric is finite (a host sync: call it rarely, e.g. when logging)."""
  leaves = jax.tree_util.tree_leaves(jax.device_get(metrics))
  return all(np.all(np.isfinite(np.asarray(x))) for x in leaves)


def copy_tree(tree):
  """A copy with its own buffers: what a learner hands out must survive its next update,
  which donates (and so invalidates) the live state's buffers."""
  return jax.tree_util.tree_map(jnp.copy, tree)


class CallPlan(NamedTuple):
  """What a learner's next `step()` runs, as pure jitted functions of the training state.

  `update(state, batches [U, B, ...]) -> (state, metrics)` is the call of the current
  phase; `after(state) -> state`, if set, runs right after it (CBPL's round end). When
  the learner's schedule has run out, `update` is None and `idle(state) -> metrics` gives
  the figures a step reports without training. A group of seeds
  (`cpq_acme.learning.seed_group.SeedGroup`) runs the same plan vmapped over its members.
  """
  update: Optional[Callable]
  after: Optional[Callable] = None
  idle: Optional[Callable] = None


class ScannedLearner(core.Learner):
  """The shape every learner of the suite shares.

  `step()` pulls `updates_per_call * batch_size` transitions from the iterator, reshapes
  them to [updates_per_call, batch_size, ...] and runs them in one jitted `lax.scan` call
  (`current_update`). `save()` and `get_variables()` hand out copies, since a jitted call
  may donate the state's buffers (`make_scanned_update(donate=True)`, CBPL's round end).

  A subclass calls `super().__init__` with its iterator, the scanned update and the
  initial state, and implements `_variables()`: {name: function returning that parameter
  set from the current state}. A learner with several phases overrides `current_update`
  or, for more than one call, `plan()` (and `_after_step` / `restore` to track its phase
  on the host). Everything a step computes goes through `plan()`, whose functions are
  pure, so `cpq_acme.learning.seed_group.SeedGroup` can run many seeds of a learner as one
  vmapped program.
  """

  def __init__(self, iterator: Iterator, updates_per_call: int, update: Callable, state):
    self._iterator = iterator
    self._updates_per_call = updates_per_call
    self._update = update
    self._state = state

  def _variables(self) -> Dict[str, Callable[[], Any]]:
    raise NotImplementedError

  @property
  def state(self):
    """The live training state (its buffers are donated by the next `step()`)."""
    return self._state

  @property
  def current_update(self):
    """The jitted call the next `step()` runs: (state, batches [U, B, ...]) -> (state, metrics)."""
    return self._update

  @property
  def updates_per_call(self) -> int:
    return self._updates_per_call

  def plan(self) -> CallPlan:
    """The jitted functions the next `step()` runs (by default `current_update` alone)."""
    return CallPlan(self.current_update)

  def lockstep_problem(self) -> Optional[str]:
    """Why seeds of this learner cannot share one program (None: they can).

    A learner whose schedule depends on values read from the device (an early stop)
    would make seeds of a group diverge; it says so here.
    """
    return None

  def pending_check(self) -> bool:
    """Whether `run_check()` must run before the next call (host counters only)."""
    return False

  def run_check(self) -> None:
    """A check of the current state before the next call (it may read the device and
    raise: CPQ's OOD detector before its policy phase)."""

  def step(self) -> Dict[str, jnp.ndarray]:
    if self.pending_check():
      self.run_check()
    plan = self.plan()
    if plan.update is None:
      return plan.idle(self._state)
    batch = stack_batches(next(self._iterator), self._updates_per_call)
    self._state, metrics = plan.update(self._state, batch)
    if plan.after is not None:
      self._state = plan.after(self._state)
    self._after_step()
    return metrics

  def _after_step(self) -> None:
    """Host-side bookkeeping after each call that trained (no device reads here, except
    where a learner's schedule needs one: CBPL's early stop)."""

  def get_variables(self, names: Sequence[str]) -> List:
    lookup = self._variables()
    unknown = [n for n in names if n not in lookup]
    if unknown:
      raise KeyError(f'{type(self).__name__} has no variables {unknown}; it has {sorted(lookup)}')
    return [copy_tree(lookup[n]()) for n in names]

  def save(self):
    return copy_tree(self._state)

  def set_state(self, state) -> None:
    """Takes `state` as the live state as it is (no copy; the host schedule is kept)."""
    self._state = state

  def restore(self, state) -> None:
    # A copy: the caller's arrays must survive the next (donating) update.
    self._state = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)
