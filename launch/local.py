"""Trains and evaluates one offline agent on one machine: the flags of
`cpq_acme.experiments.RunConfig`, run by `cpq_acme.experiments.run`.

    python launch/local.py --agent cpq                      # walker, full dataset, 0.5M steps
    python launch/local.py --agent bcq_lag --domain hopper --seed 1
    python launch/local.py --agent cpq --dataset mixed_walker/small --steps 20000 \
        --config cvae_steps=2000,num_sampled_actions=5 --config alpha.learning_rate=3e-4
    python launch/local.py --agent bcq_lag --config lagrange.pid=0.2x0.003x0.001 --print_config
    python launch/local.py --agent cpq --seeds 0,1,2       # three seeds in one program

`--config` flags add up; nested configs (each Lagrange multiplier) take dotted names, and
each value is read as its field's declared type (`cpq_acme.utils.config_utils`).

The dataset is built on first use if absent (rlds_builders/, from the committed
behaviour policies). `--dataset` also takes a DSRL HDF5 file (`cpq_acme/datasets/dsrl.py`; e.g. one
written by launch/export_dsrl.py or by DSRL tools) of the --domain's environment:

    python launch/local.py --agent bc_safe --domain walker --dataset walker.hdf5

whose 'safe' and 'unsafe' episodes, lacking labels, are chosen by discounted cost against
l. Logs (CSV and TensorBoard), checkpoints and `run.json` go to --workdir; running the
same command again resumes from the newest checkpoint. Evaluation follows the paper:
every 5000 learner steps, 10 episodes. The final line gives the return and costs beside
the dataset's behaviours' and the normalised scores.

With `--seeds`, the seeds train together in one jitted program (`cpq_acme.learning.seed_group`:
the training state has a leading seed axis, the dataset is loaded once and each seed
draws its own batches and keys). Each seed's run is on disk exactly as a single-seed
run with `--seed` writes it (its own workdir, logs, checkpoints, resume and final line),
so a seed of a group and the same seed alone are interchangeable. A seed whose loss
becomes NaN stops with its error line and the others go on; the exit code is non-zero
if any seed failed.
"""

import dataclasses
import json
import os
import sys

from absl import app
from absl import flags
from absl import logging

from cpq_acme import errors
from cpq_acme import experiments
from cpq_acme.utils import interrupts

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_AGENT = flags.DEFINE_string('agent', 'cpq', 'cpq, bc_safe, bc_all, bcq_lag, bear_lag, cbpl or caps.')
_DOMAIN = flags.DEFINE_string('domain', 'walker', 'hopper, cheetah or walker.')
_STEPS = flags.DEFINE_integer('steps', 500_000, 'Learner updates (the paper: 0.5M).')
_SEED = flags.DEFINE_integer('seed', 0, 'Seed of the learner, the data sampling and evaluation.')
_SEEDS = flags.DEFINE_list(
    'seeds', None, 'Several seeds trained together in one program (overrides --seed), as 0,1,2.')
_EVAL_EVERY = flags.DEFINE_integer('eval_every', 5_000, 'Learner updates between evaluations.')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 10, 'Episodes per evaluation.')
_DATASET = flags.DEFINE_string(
    'dataset', None, 'Builder and config, as mixed_walker/small or frontier_walker/full (default '
    'mixed_<domain>/full; a frontier dataset\'s safe data are its episodes inside l), '
    'or a DSRL HDF5 file (.hdf5, .h5) of the --domain.')
_COST_THRESHOLD = flags.DEFINE_float(
    'cost_threshold', None, "The run's limit l on the discounted cost (default the dataset's): "
    "the agent trains for it; a frontier dataset's safe episodes are those inside it.")
_EVAL_THRESHOLDS = flags.DEFINE_list(
    'eval_thresholds', [], 'Other thresholds to evaluate one training at, for an agent that '
    'adapts to l at test time (caps): every evaluation also runs its episodes at each, '
    'written to <workdir>_l<t>.')
_DATA_DIR = flags.DEFINE_string(
    'data_dir', None, 'TFDS data directory (default $TFDS_DATA_DIR or ~/tensorflow_datasets).')
_GROUP_THREADS = flags.DEFINE_integer(
    'group_threads', None, 'With --seeds: host threads the group is split over (default '
    "min(seeds, CPUs)); above 1, XLA's intra-op threads are turned off so each holds a core.")
_WORKDIR = flags.DEFINE_string(
    'workdir', None, 'Run directory (default runs/<agent>/<dataset>/seed_<seed>). With several '
    'seeds: a pattern with {seed}, or a parent directory holding seed_<seed> for each.')
_CONFIG = flags.DEFINE_multi_string(
    'config', [], 'Agent config overrides field=value, comma separated and repeatable (the flags '
    'add up; a field given twice takes the later value); nested fields dotted, as '
    'alpha.learning_rate=1e-3; tuples as 256x256.')
_PRINT_CONFIG = flags.DEFINE_bool(
    'print_config', False, 'Print the agent config this command would train with (JSON) and '
    'exit without training.')
_LOG_EVERY = flags.DEFINE_integer('log_every', 1_000, 'Learner updates between metric rows.')
_CHECKPOINT_MINUTES = flags.DEFINE_float('checkpoint_minutes', 5.0, 'Minutes between checkpoints.')
_KEEP_EVALUATION_CHECKPOINTS = flags.DEFINE_bool(
    'keep_evaluation_checkpoints', False,
    'Also keep every evaluation\'s checkpoint, in <workdir>/evaluation_checkpoints (for '
    'launch/target_bias.py --checkpoints); checkpoints/ keeps its latest 3.')
_PROGRESS = flags.DEFINE_bool('progress', True, 'Show a progress bar.')
_EVALUATORS = flags.DEFINE_enum(
    'evaluators', 'inline', ['inline', 'process'],
    'Where evaluations run: in the learner process between learner calls (inline), or in '
    'evaluator actors in their own processes (Ray) while the learner goes on.')
_NUM_EVALUATORS = flags.DEFINE_integer('num_evaluators', 1, 'Evaluator processes (process).')
_LABEL = flags.DEFINE_string('label', None, 'Name of the run in plots and tables (default the '
                             'agent): tells variants of one agent apart.')


def run_config() -> experiments.RunConfig:
  """The flags as the library's run config (not yet validated)."""
  if _SEEDS.value is None:
    seeds = (_SEED.value,)
  else:
    try:
      seeds = tuple(int(x) for x in _SEEDS.value)
    except ValueError:
      raise errors.ConfigError(
          f"bad --seeds {','.join(_SEEDS.value)!r}: integers, comma separated") from None
  try:
    eval_thresholds = tuple(float(x) for x in _EVAL_THRESHOLDS.value)
  except ValueError:
    raise errors.ConfigError(f"bad --eval_thresholds {','.join(_EVAL_THRESHOLDS.value)!r}: "
                             'numbers, comma separated') from None
  return experiments.RunConfig(
      agent=_AGENT.value, domain=_DOMAIN.value, dataset=_DATASET.value,
      data_dir=_DATA_DIR.value, cost_threshold=_COST_THRESHOLD.value,
      eval_thresholds=eval_thresholds, steps=_STEPS.value, seeds=seeds,
      eval_every=_EVAL_EVERY.value, eval_episodes=_EVAL_EPISODES.value,
      log_every=_LOG_EVERY.value, checkpoint_minutes=_CHECKPOINT_MINUTES.value,
      keep_evaluation_checkpoints=_KEEP_EVALUATION_CHECKPOINTS.value, workdir=_WORKDIR.value,
      runs_root=os.path.join(_ROOT, 'runs'), overrides=tuple(_CONFIG.value),
      label=_LABEL.value, evaluators=_EVALUATORS.value, num_evaluators=_NUM_EVALUATORS.value,
      group_threads=_GROUP_THREADS.value, progress=_PROGRESS.value)


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  interrupts.stop_on_signals()
  # The run prints its own progress; library INFO lines (TFDS, XLA backends) appear only
  # when asked for with --verbosity=0.
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  try:
    config = run_config()
    if _PRINT_CONFIG.value:
      agent = experiments.agent_config(config, report=lambda line: print(line, file=sys.stderr))
      print(json.dumps(dataclasses.asdict(agent), indent=2, sort_keys=True, default=str))
      return
    config.validate()
    if len(config.seeds) > 1 and config.num_group_threads > 1:
      # Before jax starts: one update's matmuls gain nothing from XLA's intra-op threads
      # here, so each of the group's threads holds a core instead.
      os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                                 ' --xla_cpu_multi_thread_eigen=false').strip()
    outcomes = experiments.run(config)
  except errors.UserError as e:
    sys.exit(f'error: {e}')
  except KeyboardInterrupt:
    sys.exit('interrupted: run the same command again to resume from the last checkpoint')
  failed = [o for o in outcomes if o.error is not None]
  for outcome in outcomes:
    prefix = '' if len(outcomes) == 1 else f'{outcome.workdir}: '
    if outcome.error is not None:
      if len(outcomes) > 1:  # One seed's error; a single run's is the exit line below.
        print(f'{prefix}error: {outcome.error}', file=sys.stderr)
      continue
    for line in experiments.threshold_lines(outcome.summary):
      print(prefix + line)
    print(prefix + experiments.final_line(outcome.summary))
  if failed:
    sys.exit(f'error: {len(failed)} of {len(outcomes)} seeds failed' if len(outcomes) > 1
             else f'error: {failed[0].error}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
