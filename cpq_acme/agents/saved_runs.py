"""A finished or stopped run read back from its directory, for the analysis launchers.

`load(workdir)` reads `run.json` (the agent, its config, the dataset and the evaluation
settings, as `launch/local.py` wrote them) and a checkpoint (the newest, or the one of a
given learner step), and rebuilds the run's builder and learner at that step. Every
failure is a `SavedRunError` with a one-line message. `evaluator(saved, ...)` is the run's
own evaluator and `logged_evaluation` the evaluation.csv row it logged at a step: with the
two, an analysis replays the very episodes the run evaluated.
"""

import csv
import json
import os
from typing import Any, Dict, NamedTuple, Optional, Sequence

from cpq_acme import errors
from cpq_acme.utils import checkpointing
from cpq_acme.utils import config_utils
from cpq_acme.agents import registry


class SavedRunError(errors.DataError):
  """A directory that does not hold a usable run (one-line message)."""


class SavedRun(NamedTuple):
  workdir: str
  settings: Dict[str, Any]   # run.json as written.
  agent: str
  domain: str
  dataset: str               # builder/config, e.g. 'mixed_cheetah/full'.
  seed: int
  config: Any                # The agent's typed config.
  step: int                  # The restored checkpoint's learner step.
  extra: Dict[str, Any]      # The checkpoint's extra (counters, schedule).
  builder: Any
  learner: Any               # Restored at `step`.


def read_settings(workdir: Optional[str], agents: Optional[Sequence[str]] = None,
                  what: str = 'a run') -> Dict[str, Any]:
  """run.json of `workdir`; refused if its agent is not one of `agents` (when given)."""
  path = os.path.join(workdir or '', 'run.json')
  if not workdir or not os.path.isfile(path):
    raise SavedRunError(f'--workdir {workdir!r} holds no run.json of {what}')
  try:
    with open(path) as f:
      settings = json.load(f)
  except (OSError, ValueError) as e:
    raise SavedRunError(f'cannot read {path}: {e}') from None
  if agents is not None and settings.get('agent') not in agents:
    raise SavedRunError(f"{workdir} is a run of {settings.get('agent')!r}; this reads runs of "
                        f"{', '.join(agents)}")
  return settings


def _checkpointer(workdir: str, checkpoints: Optional[str]):
  if checkpoints and not os.path.isdir(checkpoints):
    raise SavedRunError(f'{checkpoints} is not a directory of checkpoints')
  directory = checkpoints or os.path.join(workdir, 'checkpoints')
  if not os.path.isdir(directory):
    raise SavedRunError(f'{workdir} has no checkpoint')
  return checkpointing.Checkpointer(directory)


def checkpoint_steps(workdir: str, checkpoints: Optional[str] = None):
  """The learner steps of the checkpoints kept (in `workdir`/checkpoints or `checkpoints`,
  a copy of them), oldest first."""
  return _checkpointer(workdir, checkpoints).steps()


def load(workdir: Optional[str], agents: Optional[Sequence[str]] = None,
         step: Optional[int] = None, what: str = 'a run',
         checkpoints: Optional[str] = None) -> SavedRun:
  """The run of `workdir` restored at checkpoint `step` (default: the newest) of its
  checkpoints/ or of `checkpoints`, a directory of copies of them."""
  import jax
  import environments
  settings = read_settings(workdir, agents, what)
  config_cls, builder_cls, _ = registry.get(settings['agent'])
  _checkpointer(workdir, checkpoints)  # No checkpoint: refused before the builder is made.
  try:
    config = config_utils.from_dict(config_cls, settings['config'])
  except config_utils.ConfigOverrideError as e:
    raise SavedRunError(f'{workdir}: {e}') from None
  spec = environments.domain_spec(settings['domain'])
  builder = builder_cls(config, spec.observation_size, spec.action_size)
  from cpq_acme.learning import learning_utils  # pylint: disable=g-import-not-at-top
  with learning_utils.placeholder_states():  # Restored below: its first state is not compiled.
    learner = builder.make_learner(None, jax.random.PRNGKey(0))
  unrestored = SavedRun(
      workdir=workdir, settings=settings, agent=settings['agent'], domain=settings['domain'],
      dataset=settings['dataset'], seed=int(settings['seed']), config=config, step=-1,
      extra={}, builder=builder, learner=learner)
  return restore(unrestored, step, checkpoints)


def restore(saved: SavedRun, step: Optional[int] = None,
            checkpoints: Optional[str] = None) -> SavedRun:
  """`saved` at another checkpoint `step` (default: the newest) of its run: its learner is
  restored in place, so that reading many checkpoints builds one builder and learner."""
  ckpt = _checkpointer(saved.workdir, checkpoints)
  try:
    restored = ckpt.restore_latest() if step is None else ckpt.restore(step)
  except checkpointing.CorruptCheckpointError as e:
    raise SavedRunError(f'{saved.workdir}: {e}') from None
  if restored is None:
    raise SavedRunError(f'{saved.workdir} has no checkpoint')
  _, state, extra = restored
  saved.learner.restore(state)
  return saved._replace(step=int(extra['counters']['learner_steps']), extra=extra)


def each_checkpoint(saved: SavedRun, checkpoints: Optional[str] = None):
  """`saved` restored at each of its run's kept checkpoints in turn (or those of
  `checkpoints`, a directory of copies), oldest first: one builder and learner for all."""
  for step in checkpoint_steps(saved.workdir, checkpoints):
    yield restore(saved, step, checkpoints)


# launch/local.py's evaluator of seed s runs with evaluator seed EVALUATOR_SEED_BASE + s.
EVALUATOR_SEED_BASE = 10_000


def evaluator(saved: SavedRun, policy, source, record_steps: bool = False):
  """The run's own evaluator (its environment seeds, episodes an evaluation and discount),
  acting with `policy` and the parameters of `source`."""
  import environments
  from cpq_acme.evaluators import evaluation
  domain = saved.domain
  return evaluation.Evaluator(
      lambda s: environments.load(domain, seed=s), policy, source,
      num_episodes=int(saved.settings['eval_episodes']),
      discount=environments.domain_spec(domain).discount,
      seed=EVALUATOR_SEED_BASE + saved.seed, record_steps=record_steps)


def logged_evaluation(workdir: str, step: int) -> Optional[Dict[str, str]]:
  """The evaluation.csv row of learner step `step`, or None."""
  path = os.path.join(workdir, 'evaluation.csv')
  if not os.path.isfile(path):
    return None
  with open(path, newline='') as f:
    rows = [r for r in csv.DictReader(f) if int(float(r['learner_steps'])) == step]
  return rows[-1] if rows else None


def evaluation_index(saved: SavedRun) -> int:
  """The index of the evaluation the run logged at its restored step (its evaluation.csv
  row's; without one, the step over eval_every)."""
  logged = logged_evaluation(saved.workdir, saved.step)
  if logged:
    return int(float(logged['evaluation']))
  return saved.step // int(saved.settings['eval_every'])
