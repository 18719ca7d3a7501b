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
from typing import Any, Callable, Dict, List, Optional, Sequence

import jax
import numpy as np

from cpq_acme import errors
from cpq_acme.utils import checkpointing
from cpq_acme.evaluators import evaluation
from cpq_acme.learning import learning_utils
from cpq_acme.utils import loggers
from cpq_acme.evaluators import remote_evaluation
from cpq_acme.learning import seed_group


class NonFiniteLossError(errors.RunError, FloatingPointError):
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
    keep_evaluation_checkpoints: also keep the checkpoint of every evaluation, in
      `<workdir>/evaluation_checkpoints/` (a hard link where the file system allows),
      for analyses over training (`launch/analyses/target_bias.py --checkpoints`); the run's own
      `checkpoints/` keeps its latest 3 as ever. ~10 MB an evaluation for BEAR-L (9.8 MB
      on walker and cheetah).
  """
  num_steps: int = 500_000
  eval_every: int = 5_000
  log_every: int = 1_000
  checkpoint_minutes: float = 5.0
  keep_evaluation_checkpoints: bool = False

EVALUATION_CHECKPOINTS = 'evaluation_checkpoints'


def resume_step(workdir: str) -> int:
  """The learner step a run in `workdir` resumes from (0 for a new run).

  Launchers start the data iterator there (`data.make_iterator(..., start=step //
  updates_per_call)`), so a resumed run sees the batches it would have seen unstopped.
  """
  restored = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints')).restore_latest()
  return 0 if restored is None else int(restored[2]['counters']['learner_steps'])


def finished_summary(workdir: str, num_steps: int) -> Optional[Dict[str, float]]:
  """The last evaluation of a run in `workdir` that has nothing left to do, else None.

  A run has nothing left when its newest checkpoint is at `num_steps` or later, holds its
  last evaluation and no evaluation it asked for and did not receive: `run_group` would
  only return that evaluation, so a launcher can too, without the data or a learner.
  """
  restored = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints')).restore_latest()
  if restored is None:
    return None
  extra = restored[2]
  if (int(extra['counters']['learner_steps']) < num_steps or extra.get('pending_evaluations')
      or extra.get('last_evaluation') is None):
    return None
  return extra['last_evaluation']


@dataclasses.dataclass
class SeedOutcome:
  """How one seed of a group ended: its last evaluation, or the error that stopped it."""
  workdir: str
  summary: Optional[Dict[str, float]] = None
  error: Optional[Exception] = None


class _SeedRun:
  """One seed's side of a run: its checkpoints, logs, counters and evaluations."""

  def __init__(self, workdir: str, evaluations, extra_state: Optional[Dict[str, Any]]):
    os.makedirs(workdir, exist_ok=True)
    self.workdir = workdir
    self.evaluations = evaluations
    self.extra_state = extra_state or {}
    self.ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
    self.restored = self.ckpt.restore_latest()
    # learner_walltime (Acme's name): wall seconds of the training loop, evaluations and
    # checkpoints included, summed over resumes; logged so a run's speed can be read back.
    self.counters = {'learner_steps': 0, 'evaluations': 0, 'learner_walltime': 0.0}
    self.last_evaluation = None
    self.resubmit_requests = []
    if self.restored is not None:
      self.counters.update(self.restored[2]['counters'])
      self.last_evaluation = self.restored[2].get('last_evaluation')
      self.resubmit_requests = self.restored[2].get('pending_evaluations', [])
    self.learner_log = loggers.make_default_logger(workdir, 'learner', step_key='learner_steps')
    self.eval_log = loggers.make_default_logger(workdir, 'evaluation', step_key='learner_steps')
    self.ckpt_time = time.time()
    self.error: Optional[Exception] = None

  @property
  def steps(self) -> int:
    return self.counters['learner_steps']

  def save(self, learner, keep: bool = False) -> None:
    """Checkpoints the learner; `keep`: a copy in `EVALUATION_CHECKPOINTS` outlives pruning."""
    self.ckpt.save(self.steps, learner.save(),
                   {'counters': dict(self.counters), 'last_evaluation': self.last_evaluation,
                    'pending_evaluations': self.evaluations.pending(), **self.extra_state})
    self.ckpt_time = time.time()
    if keep:
      self.ckpt.keep(self.steps, os.path.join(self.workdir, EVALUATION_CHECKPOINTS))

  def record(self, results, on_summary: Callable[[Dict[str, float]], None]) -> None:
    for summary in results:
      self.eval_log.write(summary)
      if (self.last_evaluation is None
          or summary['learner_steps'] >= self.last_evaluation['learner_steps']):
        self.last_evaluation = summary
      on_summary(summary)

  def evaluate(self, learner, on_summary) -> None:
    """Requests an evaluation of the current parameters (inline: runs it now)."""
    (params,) = learner.get_variables(['policy'])
    self.evaluations.submit(self.counters['evaluations'], self.steps, params)
    self.counters['evaluations'] += 1
    self.record(self.evaluations.poll(), on_summary)

  def check_finite(self, row: Dict[str, float]) -> bool:
    """False (and the seed's error set) if a metric is NaN or infinite."""
    if learning_utils.all_finite(row):
      return True
    bad = sorted(k for k, v in row.items() if not np.isfinite(v))
    self.error = NonFiniteLossError(
        f"non-finite {', '.join(bad)} at learner step {self.steps}; the checkpoint at step "
        f'{self.ckpt.latest_step()} is kept (lower the learning rates or check the data)')
    return False

  def resubmit(self) -> None:
    """Submits the evaluations a stopped run had asked for and not received."""
    for request in self.resubmit_requests:
      self.evaluations.submit(*request)

  def finish(self, learner, on_summary) -> None:
    """The final evaluation (if not yet asked for) and the checkpoint that holds it."""
    if self.last_evaluation is None and not self.evaluations.pending():
      self.evaluate(learner, on_summary)  # A finished run from a checkpoint without it.
    if self.evaluations.pending():
      self.record(self.evaluations.drain(), on_summary)
      self.save(learner)

  def close(self) -> None:
    self.learner_log.close()
    self.eval_log.close()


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
      evaluations object of `cpq_acme.evaluators.remote_evaluation` (inline or evaluator processes).
    config: the schedule.
    workdir: CSV and TensorBoard logs and checkpoints go here; a run resumes from it.
    updates_per_call: updates per `learner.step()`; eval_every and log_every are
      rounded to multiples of it.
    progress: show a tqdm bar with the latest evaluation.
    on_evaluation: called with each evaluation's figures (e.g. to print them).
    extra_state: stored in each checkpoint beside the counters (e.g. the config).

  Raises:
    NonFiniteLossError: a learner metric became NaN or infinite.
  """
  # An Evaluator reading the learner itself: run inline (the parameters sent are unused).
  evaluations = (remote_evaluation.InlineEvaluations(lambda _: evaluator)
                 if isinstance(evaluator, evaluation.Evaluator) else evaluator)
  (outcome,) = run_group(
      seed_group.SingleLearner(learner), [evaluations], config, [workdir], updates_per_call,
      progress=progress,
      on_evaluation=None if on_evaluation is None else lambda _, s: on_evaluation(s),
      extra_states=[extra_state])
  if outcome.error is not None:
    raise outcome.error
  return outcome.summary


def run_group(group, evaluations: Sequence, config: OfflineConfig, workdirs: Sequence[str],
              updates_per_call: int, progress: bool = True,
              on_evaluation: Optional[Callable[[int, Dict[str, float]], None]] = None,
              extra_states: Optional[Sequence[Optional[Dict[str, Any]]]] = None
              ) -> List[SeedOutcome]:
  """Trains the seeds of `group` together; each seed is a run of its own on disk.

  Seed i has its own workdir (CSV and TensorBoard logs, checkpoints), evaluations and
  resume, exactly as a single-seed `run` writes them. A seed whose metrics become NaN
  stops with its `NonFiniteLossError` (its last checkpoint kept) and leaves the group;
  the others go on. Seeds that have finished are not trained again; the seeds still to
  train must resume from the same learner step (they checkpoint together).

  Args:
    group: a `seed_group.SeedGroup` (or `seed_group.SingleLearner`): `step()` returns
      metrics with a leading seed axis; `member(i)`, `restore(i, state)`, `remove(i)`.
    evaluations: one evaluations object (`cpq_acme.evaluators.remote_evaluation`) per seed.
    config: the schedule, shared by the seeds.
    workdirs: one per seed.
    updates_per_call: updates per `group.step()` for each seed.
    progress: one tqdm bar for the group.
    on_evaluation: called with (seed index, figures) for each evaluation.
    extra_states: per seed, stored in each checkpoint beside the counters.

  Returns:
    One `SeedOutcome` per seed, in order.
  """
  import tqdm

  if not len(group) == len(evaluations) == len(workdirs):
    raise ValueError(f'{len(group)} learners, {len(evaluations)} evaluations and '
                     f'{len(workdirs)} workdirs: one each per seed')
  extra_states = list(extra_states or [None] * len(workdirs))
  runs = [_SeedRun(w, e, x) for w, e, x in zip(workdirs, evaluations, extra_states)]
  every = lambda n: max(updates_per_call, (n // updates_per_call) * updates_per_call)
  eval_every, log_every = every(config.eval_every), every(config.log_every)
  active = list(range(len(runs)))  # Seed indices in group order.
  bar = None

  def reporter(i):
    def on_summary(summary):
      if bar is not None:
        bar.set_postfix(**({'seed': i} if len(runs) > 1 else {}),
                        ret=f"{summary['episode_return']:.1f}",
                        cost=f"{summary['episode_cost']:.1f}",
                        dcost=f"{summary['discounted_cost']:.2f}", refresh=False)
      if on_evaluation is not None:
        on_evaluation(i, summary)
    return on_summary

  def leave(pos):
    """Seed active[pos] leaves the group (finished or stopped)."""
    group.remove(pos)
    del active[pos]

  try:
    for pos, run_ in enumerate(runs):
      if run_.restored is not None:
        group.restore(pos, run_.restored[1])
    for pos in reversed(range(len(runs))):  # Finished seeds: their tail only.
      run_ = runs[pos]
      if run_.steps >= config.num_steps:
        run_.resubmit()
        run_.finish(group.member(pos), reporter(pos))
        leave(pos)
    steps = {runs[i].steps for i in active}
    if len(steps) > 1:
      raise seed_group.LockstepError(
          'the seeds to train are at different learner steps (' +
          ', '.join(f'{runs[i].workdir}: {runs[i].steps}' for i in active) +
          '); resume them one at a time')
    start = steps.pop() if steps else config.num_steps
    bar = tqdm.tqdm(total=config.num_steps, initial=start, disable=not progress or not active,
                    unit='upd', dynamic_ncols=True, mininterval=1.0)
    for pos, i in enumerate(active):
      runs[i].resubmit()
      if runs[i].steps == 0 and runs[i].restored is None:
        runs[i].evaluate(group.member(pos), reporter(i))  # The untrained policy: step 0.
    step = start
    clock = time.time()
    while active and step < config.num_steps:
      metrics = group.step()
      step += updates_per_call
      now = time.time()
      for i in active:
        runs[i].counters['learner_steps'] = step
        runs[i].counters['learner_walltime'] += now - clock
      clock = now
      bar.update(updates_per_call)
      if step % log_every == 0 or step >= config.num_steps:
        host = jax.device_get(metrics)  # The only host sync of the loop.
        for pos in reversed(range(len(active))):
          i = active[pos]
          row = loggers.to_numbers(seed_group.tree_slice(host, pos))
          if not runs[i].check_finite(row):
            runs[i].record(runs[i].evaluations.drain(), reporter(i))
            leave(pos)
            continue
          runs[i].learner_log.write({**row, 'learner_steps': step,
                                     'learner_walltime': runs[i].counters['learner_walltime']})
          runs[i].record(runs[i].evaluations.poll(), reporter(i))
      if step % eval_every == 0 or step >= config.num_steps:
        for pos, i in enumerate(active):
          runs[i].evaluate(group.member(pos), reporter(i))
          runs[i].save(group.member(pos), keep=config.keep_evaluation_checkpoints)
      elif active and time.time() - runs[active[0]].ckpt_time >= 60 * config.checkpoint_minutes:
        for pos, i in enumerate(active):
          runs[i].save(group.member(pos))
    for pos, i in enumerate(active):
      runs[i].finish(group.member(pos), reporter(i))
  finally:
    if bar is not None:
      bar.close()
    for run_ in runs:
      run_.close()
  return [SeedOutcome(r.workdir, r.last_evaluation, r.error) for r in runs]
