"""The offline training run: a learner on a fixed dataset, evaluated by separate actors.

The learner pulls batches from its iterator and runs `updates_per_call` updates per
`step()`; every `eval_every` learner updates the run requests an evaluation of that
step's policy parameters. Evaluations run inline (an `evaluation.Evaluator` reading the
learner as its variable source, or `remote_evaluation.InlineEvaluations`) or in
evaluator processes (`remote_evaluation.RayEvaluations`: the learner never waits; each
result is logged with the learner step it evaluated when it arrives). The run checkpoints
the learner, its counters and the evaluations not yet answered at every evaluation and
every few minutes, and resumes from the newest checkpoint in `workdir` (re-submitting
those evaluations).
"""

import dataclasses
import os
import time
from typing import Any, Callable, Dict, Optional

import numpy as np

from cpq_acme import checkpointing
from cpq_acme import evaluation
from cpq_acme import learning_utils
from cpq_acme import loggers


class NonFiniteLossError(FloatingPointError):
  """A learner metric became NaN or infinite; the last checkpoint is kept."""


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
  """The schedule of an offline run.

  Attributes:
    num_steps: learner updates in all (the paper: 0.5M; the CVAE pre-training of
      CPQ counts among them).
    eval_every: learner updates between evaluations (the paper: 5000).
    log_every: learner updates between learner-metric log rows (each is a host sync).
    checkpoint_minutes: wall-clock minutes between checkpoints (also at every
      evaluation and at the end).
  """
  num_steps: int = 500_000
  eval_every: int = 5_000
  log_every: int = 1_000
  checkpoint_minutes: float = 5.0


class _LearnerEvaluations:
  """An `evaluation.Evaluator` that reads the learner directly, run inline."""

  def __init__(self, evaluator: evaluation.Evaluator):
    self._evaluator = evaluator
    self._done = []

  def submit(self, index, step, params):
    del params  # The evaluator pulls the same parameters from the learner.
    summary = dict(self._evaluator.run(evaluation=index))
    summary['learner_steps'] = step
    self._done.append(summary)

  def poll(self):
    done, self._done = self._done, []
    return done

  drain = poll

  def pending(self):
    return []

  def close(self):
    pass


def run(learner, evaluator, config: OfflineConfig, workdir: str,
        updates_per_call: int, progress: bool = True,
        on_evaluation: Optional[Callable[[Dict[str, float]], None]] = None,
        extra_state: Optional[Dict[str, Any]] = None) -> Dict[str, float]:
  """Trains `learner` for `config.num_steps` updates; returns the last evaluation.

  A finished run found in `workdir` is not trained or evaluated again: its last
  evaluation (kept in the checkpoint) is returned.

  Args:
    learner: a `core.Learner` whose `step()` runs `updates_per_call` updates.
    evaluator: an `evaluation.Evaluator` reading the learner's parameters, or an
      evaluations object of `cpq_acme.remote_evaluation` (inline or evaluator processes).
    config: the schedule.
    workdir: CSV and TensorBoard logs and checkpoints go here; a run resumes from it.
    updates_per_call: updates per `learner.step()`; eval_every and log_every are
      rounded to multiples of it.
    progress: show a tqdm bar with the latest evaluation.
    on_evaluation: called with each evaluation's figures (e.g. to print them).
    extra_state: stored in each checkpoint beside the counters (e.g. the config).
  """
  import tqdm

  evaluations = (_LearnerEvaluations(evaluator) if isinstance(evaluator, evaluation.Evaluator)
                 else evaluator)
  os.makedirs(workdir, exist_ok=True)
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
  restored = ckpt.restore_latest()
  counters = {'learner_steps': 0, 'evaluations': 0}
  last_evaluation = None
  resubmit = []
  if restored is not None:
    counters.update(restored[2]['counters'])
    last_evaluation = restored[2].get('last_evaluation')
    resubmit = restored[2].get('pending_evaluations', [])
    learner.restore(restored[1])

  learner_log = loggers.make_default_logger(workdir, 'learner', step_key='learner_steps')
  eval_log = loggers.make_default_logger(workdir, 'evaluation', step_key='learner_steps')
  every = lambda n: max(updates_per_call, (n // updates_per_call) * updates_per_call)
  eval_every, log_every = every(config.eval_every), every(config.log_every)
  last = {'eval': last_evaluation, 'ckpt_time': time.time()}

  bar = tqdm.tqdm(total=config.num_steps, initial=counters['learner_steps'],
                  disable=not progress, unit='upd', dynamic_ncols=True, mininterval=1.0)

  def save():
    ckpt.save(counters['learner_steps'], learner.save(),
              {'counters': dict(counters), 'last_evaluation': last['eval'],
               'pending_evaluations': evaluations.pending(), **(extra_state or {})})
    last['ckpt_time'] = time.time()

  def record(results):
    for summary in results:
      eval_log.write(summary)
      if last['eval'] is None or summary['learner_steps'] >= last['eval']['learner_steps']:
        last['eval'] = summary
      bar.set_postfix(ret=f"{summary['episode_return']:.1f}",
                      cost=f"{summary['episode_cost']:.1f}",
                      dcost=f"{summary['discounted_cost']:.2f}", refresh=False)
      if on_evaluation is not None:
        on_evaluation(summary)

  def evaluate():
    """Requests an evaluation of the current parameters (inline: runs it now)."""
    (params,) = learner.get_variables(['policy'])
    evaluations.submit(counters['evaluations'], counters['learner_steps'], params)
    counters['evaluations'] += 1
    record(evaluations.poll())

  try:
    for request in resubmit:  # Evaluations a stopped run had asked for and not received.
      evaluations.submit(*request)
    if counters['learner_steps'] == 0 and restored is None:
      evaluate()  # The untrained policy: the curves start at step 0, as in the paper.
    while counters['learner_steps'] < config.num_steps:
      metrics = learner.step()
      counters['learner_steps'] += updates_per_call
      bar.update(updates_per_call)
      steps = counters['learner_steps']
      if steps % log_every == 0 or steps >= config.num_steps:
        row = loggers.to_numbers(metrics)  # The only host sync of the loop.
        if not learning_utils.all_finite(row):
          bad = sorted(k for k, v in row.items() if not np.isfinite(v))
          raise NonFiniteLossError(
              f"non-finite {', '.join(bad)} at learner step {steps}; the checkpoint at step "
              f'{ckpt.latest_step()} is kept (lower the learning rates or check the data)')
        learner_log.write({**row, 'learner_steps': steps})
        record(evaluations.poll())
      if steps % eval_every == 0 or steps >= config.num_steps:
        evaluate()
        save()
      elif time.time() - last['ckpt_time'] >= 60 * config.checkpoint_minutes:
        save()
    if last['eval'] is None and not evaluations.pending():
      evaluate()  # A finished run from a checkpoint without its evaluation.
    if evaluations.pending():
      record(evaluations.drain())
      save()  # The final checkpoint holds the final evaluation.
  finally:
    bar.close()
    learner_log.close()
    eval_log.close()
  return last['eval']
