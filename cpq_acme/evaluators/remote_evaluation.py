"""Evaluations requested by a learner's run: inline, or by evaluator actors in other processes.

An offline run asks for evaluation k of the parameters of learner step t with
`submit(k, t, params)` and collects finished evaluations with `poll()` (and, at the end,
`drain()`). Two implementations of that one interface:

- `InlineEvaluations`: runs the `evaluation.Evaluator` at once, in the learner's process
  (the learner waits for it; the default, fastest on this 2-core machine).
- `RayEvaluations`: `num_actors` Ray actors, each an `Evaluator` in its own process. The
  learner publishes each evaluation's parameters with the request (`ray.put`, numpy) and
  goes on at once; an actor runs the episodes and returns the figures with the learner
  step they belong to. An actor that dies is restarted by Ray and its unfinished
  evaluations are retried (`max_restarts`/`max_task_retries`), so killing an evaluator
  process loses no learner progress and no evaluation. Requests not yet answered are
  listed by `pending()` so a checkpoint can keep them and a resumed run re-submits them.

The figures of evaluation k do not depend on where it runs: the episode seeds and the
policy key are functions of (evaluator seed, k) (`evaluation.Evaluator`).
"""

from typing import Any, Callable, Dict, List, Tuple

import jax
import numpy as np

from cpq_acme import core
from cpq_acme.evaluators import evaluation

# (evaluation index, learner step, policy parameters as numpy arrays)
Request = Tuple[int, int, Any]


class FixedSource(core.VariableSource):
  """A variable source serving the parameters it was last given."""

  def __init__(self, params=None):
    self.params = params

  def get_variables(self, names):
    return [self.params for _ in names]


def _run(evaluator: evaluation.Evaluator, source: FixedSource, request: Request) -> Dict[str, float]:
  index, step, params = request
  source.params = params
  summary = dict(evaluator.run(evaluation=index))
  summary['learner_steps'] = step
  return summary


class InlineEvaluations:
  """Evaluations run at once in this process (the learner waits)."""

  def __init__(self, make_evaluator: Callable[[core.VariableSource], evaluation.Evaluator]):
    self._source = FixedSource()
    self._evaluator = make_evaluator(self._source)
    self._done: List[Dict[str, float]] = []

  def submit(self, index: int, step: int, params) -> None:
    self._done.append(_run(self._evaluator, self._source, (index, step, params)))

  def poll(self) -> List[Dict[str, float]]:
    done, self._done = self._done, []
    return done

  def drain(self) -> List[Dict[str, float]]:
    return self.poll()

  def pending(self) -> List[Request]:
    return []

  def close(self) -> None:
    pass


class _EvaluatorActor:
  """The Ray actor: one Evaluator, its environments and its jitted policy, in one process."""

  def __init__(self, make_evaluator):
    self._source = FixedSource()
    self._evaluator = make_evaluator(self._source)

  def run(self, request: Request) -> Dict[str, float]:
    return _run(self._evaluator, self._source, request)

  def pid(self) -> int:
    import os  # pylint: disable=g-import-not-at-top
    return os.getpid()


class RayEvaluations:
  """Evaluations by `num_actors` evaluator actors in their own processes (Ray).

  `xla_single_thread` (default) runs each actor's XLA on one thread, so that an actor holds
  one core. Its figures then equal those of an inline evaluation under the same XLA flags;
  against a multi-threaded inline evaluation they may differ on some CPUs, where the two
  matrix-product kernels round differently and the dynamics grow the last bit into other
  episodes (both are evaluations of the same policy; neither is more correct).
  """

  def __init__(self, make_evaluator: Callable[[core.VariableSource], evaluation.Evaluator],
               num_actors: int = 1, xla_single_thread: bool = True):
    import ray  # pylint: disable=g-import-not-at-top
    if not ray.is_initialized():
      raise RuntimeError('RayEvaluations needs ray.init() first')
    env_vars = {'TF_CPP_MIN_LOG_LEVEL': '2', 'MUJOCO_GL': 'egl'}
    if xla_single_thread:
      env_vars['XLA_FLAGS'] = '--xla_cpu_multi_thread_eigen=false'
    actor = ray.remote(num_cpus=0, max_restarts=-1, max_task_retries=-1,
                       runtime_env={'env_vars': env_vars})(_EvaluatorActor)
    self._ray = ray
    self._actors = [actor.remote(make_evaluator) for _ in range(num_actors)]
    self._next = 0
    self._pending: Dict[Any, Request] = {}

  @property
  def actors(self):
    return list(self._actors)

  def submit(self, index: int, step: int, params) -> None:
    request = (index, step, jax.tree_util.tree_map(np.asarray, jax.device_get(params)))
    actor = self._actors[self._next % len(self._actors)]
    self._next += 1
    self._pending[actor.run.remote(request)] = request

  def _collect(self, timeout) -> List[Dict[str, float]]:
    if not self._pending:
      return []
    ready, _ = self._ray.wait(list(self._pending), num_returns=len(self._pending),
                              timeout=timeout)
    done = []
    for ref in ready:
      del self._pending[ref]
      done.append(self._ray.get(ref))
    return sorted(done, key=lambda s: s['evaluation'])

  def poll(self) -> List[Dict[str, float]]:
    """The evaluations finished so far (never waits)."""
    return self._collect(timeout=0)

  def drain(self) -> List[Dict[str, float]]:
    """Waits for every submitted evaluation."""
    return self._collect(timeout=None)

  def pending(self) -> List[Request]:
    return sorted(self._pending.values(), key=lambda r: r[0])

  def close(self) -> None:
    for actor in self._actors:
      self._ray.kill(actor)
    self._actors = []
