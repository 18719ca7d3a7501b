"""Trains and evaluates one offline agent on one machine.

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
l. Logs (CSV and TensorBoard), checkpoints and `run.json` go to --workdir; running the same command again resumes from the newest checkpoint.
Evaluation follows the paper: every 5000 learner steps, 10 episodes.

With `--seeds`, the seeds train together in one jitted program (`cpq_acme.learning.seed_group`:
the training state has a leading seed axis, the dataset is loaded once and each seed
draws its own batches and keys). Each seed's run is on disk exactly as a single-seed
run with `--seed` writes it (its own workdir, logs, checkpoints, resume and final line),
so a seed of a group and the same seed alone are interchangeable. A seed whose loss
becomes NaN stops with its error line and the others go on; the exit code is non-zero
if any seed failed.
"""

import atexit
import dataclasses
import functools
import json
import math
import os
import sys

from absl import app
from absl import flags
from absl import logging

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_AGENT = flags.DEFINE_string('agent', 'cpq', 'cpq, bc_safe, bc_all, bcq_lag, bear_lag or cbpl.')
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


class RunMismatchError(ValueError):
  """The workdir holds a run with other settings."""


class SeedsError(ValueError):
  """Bad --seeds, or seeds that would share a workdir."""


DSRL_SUFFIXES = ('.hdf5', '.h5')


def _data_source(domain: str):
  """The --dataset of a run: (its name in run.json, its folder name under runs/,
  load(selection) -> types.Transition, how its safe/unsafe selection is made, the limit l
  of runs on it). Checks the name now; reads the data on load."""
  import environments
  from cpq_acme.datasets import data
  from cpq_acme.datasets import dsrl
  from rlds_builders import datasets
  from rlds_builders import mixed

  name = _DATASET.value or f'mixed_{domain}/full'
  if name.endswith(DSRL_SUFFIXES):
    if not os.path.isfile(name):
      raise dsrl.DSRLFileError(f'DSRL file {name} does not exist')
    spec = environments.domain_spec(domain)
    arrays = functools.cache(lambda: dsrl.read_hdf5(name))  # CPQ loads twice: all and safe.

    def load_dsrl(selection):
      return dsrl.to_transitions(
          dsrl.select(arrays(), selection, spec.cost_threshold, spec.discount))
    stem = os.path.splitext(os.path.basename(name))[0]
    rule = f'discounted_cost <= {spec.cost_threshold:g}'
    return f'dsrl:{os.path.normpath(name)}', f'dsrl_{stem}', load_dsrl, rule, spec.cost_threshold

  parsed = datasets.parse(name)
  dataset = str(parsed)
  if parsed.domain != domain:
    raise data.DatasetError(f'dataset {dataset} is of domain {parsed.domain}, not {domain}')

  dataset_dir = functools.cache(lambda: datasets.build(  # Built or checked once.
      parsed, data_dir=_DATA_DIR.value or mixed.default_data_dir()))
  # Frontier data select by cost (DSRL's rule), the mixed data by behaviour label.
  threshold = parsed.cost_threshold if parsed.selects_by_cost else None
  rule = ("policy == 'safe'" if threshold is None else f'discounted_cost <= {threshold:g}')

  def load_rlds(selection):
    return data.load_transitions(dataset_dir(), selection=selection, cost_threshold=threshold)
  return dataset, dataset.replace('/', '_'), load_rlds, rule, parsed.cost_threshold


def _dataset_threshold():
  """The limit l of the --dataset when it is one of this suite's (frontier data may have
  their own), else None (the domain's)."""
  from rlds_builders import datasets
  if not _DATASET.value or _DATASET.value.endswith(DSRL_SUFFIXES):
    return None
  return datasets.parse(_DATASET.value).cost_threshold


def _check_workdir(workdir: str, settings: dict) -> None:
  """Writes run.json, or checks that an existing one describes the same run."""
  path = os.path.join(workdir, 'run.json')
  if os.path.exists(path):
    with open(path) as f:
      old = json.load(f)
    keys = ('agent', 'domain', 'dataset', 'seed', 'config')
    diff = [k for k in keys if old.get(k) != settings.get(k)]
    if diff:
      raise RunMismatchError(
          f"{workdir} holds a run with other {', '.join(diff)} "
          f"({', '.join(f'{k}={old.get(k)!r}' for k in diff)}); choose another --workdir")
  os.makedirs(workdir, exist_ok=True)
  with open(path + '.tmp', 'w') as f:
    json.dump(settings, f, indent=2, sort_keys=True, default=str)
  os.replace(path + '.tmp', path)


def _seeds():
  if _SEEDS.value is None:
    return [_SEED.value]
  try:
    seeds = [int(x) for x in _SEEDS.value]
  except ValueError:
    raise SeedsError(f"bad --seeds {','.join(_SEEDS.value)!r}: integers, comma separated") from None
  if not seeds or len(set(seeds)) != len(seeds):
    raise SeedsError(f"bad --seeds {','.join(_SEEDS.value)!r}: distinct integers")
  return seeds


def _group_threads(num_seeds: int) -> int:
  return max(1, _GROUP_THREADS.value or min(num_seeds, os.cpu_count() or 1))


def _workdir(agent_name: str, dataset_folder: str, seed: int, num_seeds: int) -> str:
  pattern = _WORKDIR.value
  if pattern is None:
    return os.path.join(_ROOT, 'runs', agent_name, dataset_folder, f'seed_{seed}')
  if '{seed}' in pattern:
    return pattern.format(seed=seed)
  return pattern if num_seeds == 1 else os.path.join(pattern, f'seed_{seed}')


class FlagError(ValueError):
  """A count or a time among the flags that cannot be (one line)."""


def _check_flags() -> None:
  """Counts at least 1 and a positive checkpoint interval, before any work."""
  for flag in (_STEPS, _EVAL_EVERY, _EVAL_EPISODES, _LOG_EVERY, _NUM_EVALUATORS):
    if flag.value < 1:
      raise FlagError(f'--{flag.name} {flag.value}: must be at least 1')
  if _GROUP_THREADS.value is not None and _GROUP_THREADS.value < 1:
    raise FlagError(f'--group_threads {_GROUP_THREADS.value}: must be at least 1')
  if not (_CHECKPOINT_MINUTES.value > 0 and math.isfinite(_CHECKPOINT_MINUTES.value)):
    raise FlagError(f'--checkpoint_minutes {_CHECKPOINT_MINUTES.value}: must be a positive number')


def train(agent_name: str, domain: str) -> list:
  """Trains the run (or the seeds of a group); returns one offline_training.SeedOutcome
  per seed, each with the domain's cost threshold added to its summary."""
  import jax

  import environments
  from cpq_acme.datasets import data
  from cpq_acme.experiments import offline_training
  from cpq_acme.evaluators import remote_evaluation
  from cpq_acme.learning import seed_group
  from cpq_acme.utils import workdir_lock
  from cpq_acme.agents import registry
  from cpq_acme.agents import saved_runs

  registry.check_agent(agent_name)
  environments.check_domain(domain)
  _check_flags()
  seeds = _seeds()
  dataset, dataset_folder, load, selection_rule, threshold = _data_source(domain)
  spec = dataclasses.replace(environments.domain_spec(domain), cost_threshold=threshold)

  config = make_config(agent_name, domain, report=print, cost_threshold=threshold)
  _, builder_cls, _ = registry.get(agent_name)
  workdirs = [_workdir(agent_name, dataset_folder, seed, len(seeds)) for seed in seeds]
  if len(set(workdirs)) != len(workdirs):
    raise SeedsError(f'the seeds would share a workdir ({_WORKDIR.value}): give --workdir a '
                     '{seed} or a parent directory')
  for workdir in workdirs:  # One run a workdir, held until this program ends.
    atexit.register(workdir_lock.hold(workdir).release)
  for seed, workdir in zip(seeds, workdirs):
    settings = {'agent': agent_name, 'label': _LABEL.value or agent_name, 'domain': domain,
                'dataset': dataset, 'seed': seed, 'safe_selection': selection_rule,
                'config': dataclasses.asdict(config), 'steps': _STEPS.value,
                'eval_every': _EVAL_EVERY.value, 'eval_episodes': _EVAL_EPISODES.value,
                'cost_threshold': spec.cost_threshold,
                'episode_cost_limit': spec.episode_cost_limit}
    _check_workdir(workdir, json.loads(json.dumps(settings, default=str)))

  builder = builder_cls(config, spec.observation_size, spec.action_size)
  transitions = load(builder.data_selection)
  data.check_spec(transitions, spec.observation_size, spec.action_size, dataset, domain)
  n = len(transitions.reward)
  where = workdirs[0] if len(seeds) == 1 else f"{len(seeds)} seeds ({', '.join(workdirs)})"
  print(f'{agent_name} on {dataset} ({builder.data_selection} data: {n} transitions), '
        f'threshold l = {spec.cost_threshold:g} discounted '
        f'(~{spec.episode_cost_limit:.0f} per episode); workdir {where}')

  # Seed s: its learner key and data seed as a single-seed run derives them.
  keys = [jax.random.split(jax.random.PRNGKey(seed)) for seed in seeds]
  data_seeds = [int(jax.random.randint(k_data, (), 0, 2**31 - 1)) for _, k_data in keys]
  upc = builder.config.updates_per_call
  start = min(offline_training.resume_step(w) for w in workdirs) // upc
  learner_kwargs = {}
  if getattr(builder, 'held_out_share', 0.0) > 0:  # CPQ: pairs for its detector check.
    transitions, learner_kwargs['held_out'] = data.split_held_out(
        transitions, builder.held_out_share)
  size = builder.iterator_batch_size
  if len(seeds) == 1:
    make_iterator = lambda x, offset: data.make_iterator(x, size, data_seeds[0] + offset, start)
  else:
    make_iterator = lambda x, offset: data.make_group_iterator(
        x, size, [s + offset for s in data_seeds], start)
  iterator = make_iterator(transitions, 0)
  clone_selection = getattr(builder, 'clone_selection', None)
  if clone_selection:  # CPQ's warm start clones the safe episodes: their own batches.
    clone = load(clone_selection)
    print(f'{agent_name} warm start clones the {clone_selection} data '
          f'({len(clone.reward)} transitions)')
    iterator = data.zip_iterators(iterator, make_iterator(clone, 1))
    del clone
  if len(seeds) == 1:
    group = seed_group.SingleLearner(builder.make_learner(iterator, keys[0][0], **learner_kwargs))
  else:
    group = seed_group.SeedGroup(
        [builder.make_learner(None, k_learner, **learner_kwargs) for k_learner, _ in keys],
        iterator, num_threads=_group_threads(len(seeds)))
  del transitions  # Held by the iterator's tensors.
  factories = [_evaluator_factory(agent_name, config, domain, _EVAL_EPISODES.value,
                                  saved_runs.EVALUATOR_SEED_BASE + seed)
               for seed in seeds]
  if _EVALUATORS.value == 'process':
    import ray
    os.environ.setdefault('RAY_worker_niceness', '0')  # Ray's default 15 starves them here.
    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    evaluations = [remote_evaluation.RayEvaluations(f, _NUM_EVALUATORS.value) for f in factories]
  else:
    evaluations = [remote_evaluation.InlineEvaluations(f) for f in factories]
  schedule = offline_training.OfflineConfig(
      num_steps=_STEPS.value, eval_every=_EVAL_EVERY.value, log_every=_LOG_EVERY.value,
      checkpoint_minutes=_CHECKPOINT_MINUTES.value,
      keep_evaluation_checkpoints=_KEEP_EVALUATION_CHECKPOINTS.value)
  try:
    outcomes = offline_training.run_group(group, evaluations, schedule, workdirs, upc,
                                          progress=_PROGRESS.value)
  finally:
    for e in evaluations:
      e.close()
    if _EVALUATORS.value == 'process':
      ray.shutdown()
  for outcome in outcomes:
    if outcome.summary is not None:
      outcome.summary['cost_threshold'] = spec.cost_threshold
  return outcomes


def _evaluator_factory(agent_name, config, domain, num_episodes, seed):
  """source -> the run's Evaluator; holds only names and the config, so an evaluator
  process (Ray pickles it) builds its own environments and policy from them."""

  def make_evaluator(source):
    import environments
    from cpq_acme.evaluators import evaluation
    from cpq_acme.agents import registry
    spec = environments.domain_spec(domain)
    _, builder_cls, _ = registry.get(agent_name)
    builder = builder_cls(config, spec.observation_size, spec.action_size)
    return evaluation.Evaluator(
        lambda s: environments.load(domain, seed=s), builder.make_evaluation_policy(), source,
        num_episodes=num_episodes, discount=spec.discount, seed=seed)

  return make_evaluator


def make_config(agent_name: str, domain: str, report=None, cost_threshold=None):
  """The agent's config: its defaults (the domain's among them), the cost threshold (the
  dataset's `cost_threshold`, else the domain's), the --config flags, then (for an agent with a schedule of fixed length, CBPL,
  whose --config sets none of its lengths) that schedule fitted to --steps.

  `report(line)`, when given, is told of the fitting, or warned when a schedule the user
  set does not fill --steps."""
  import environments
  from cpq_acme.utils import config_utils
  from cpq_acme.agents import registry

  registry.check_agent(agent_name)
  environments.check_domain(domain)
  overrides = config_utils.parse_overrides(_CONFIG.value)
  config_cls, _, _ = registry.get(agent_name)
  fixed = {}
  if 'cost_threshold' in {f.name for f in dataclasses.fields(config_cls)}:
    fixed['cost_threshold'] = (environments.domain_spec(domain).cost_threshold
                               if cost_threshold is None else cost_threshold)
  config = registry.make_config(agent_name, overrides, domain=domain, **fixed)
  fitted = registry.fitted_schedule(agent_name, config, _STEPS.value, overrides)
  if fitted:
    config = config_utils.override(config, fitted)
    if report:
      report(f'{agent_name} schedule fitted to --steps {_STEPS.value}: '
             f'{config_utils.format_overrides(fitted)} ({config.num_rounds} rounds)')
  elif report:
    warning = registry.schedule_warning(agent_name, config, _STEPS.value)
    if warning:
      report(f'warning: {warning} (--config set it; --steps {_STEPS.value})')
  return config


def _user_errors():
  """The exceptions that mean bad input or a stopped run: printed as one line."""
  import environments
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.utils import checkpointing
  from cpq_acme.datasets import data
  from cpq_acme.datasets import dsrl
  from cpq_acme.experiments import offline_training
  from cpq_acme.learning import ood_detector
  from cpq_acme.learning import seed_group
  from cpq_acme.utils import workdir_lock
  from cpq_acme.agents import registry
  from rlds_builders import mixed
  return (environments.UnknownDomainError, ood_detector.DetectorError, mixed.DatasetConfigError,
          registry.UnknownAgentError, registry.AgentNotAvailableError,
          registry.ConfigOverrideError, data.DatasetError, dsrl.DSRLFileError,
          behaviour_policy.PolicyFileError, checkpointing.CorruptCheckpointError,
          offline_training.NonFiniteLossError, RunMismatchError, SeedsError,
          seed_group.LockstepError, workdir_lock.WorkdirError, FlagError)


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  # The run prints its own progress; library INFO lines (TFDS, XLA backends) appear only
  # when asked for with --verbosity=0.
  if not flags.FLAGS['verbosity'].present:
    logging.set_verbosity(logging.WARNING)
  try:
    if _PRINT_CONFIG.value:
      config = make_config(_AGENT.value, _DOMAIN.value,
                           report=lambda line: print(line, file=sys.stderr),
                           cost_threshold=_dataset_threshold())
      print(json.dumps(dataclasses.asdict(config), indent=2, sort_keys=True, default=str))
      return
    seeds = _seeds()
    if len(seeds) > 1 and _group_threads(len(seeds)) > 1:
      # Before jax starts: one update's matmuls gain nothing from XLA's intra-op threads
      # here, so each of the group's threads holds a core instead.
      os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                                 ' --xla_cpu_multi_thread_eigen=false').strip()
    outcomes = train(_AGENT.value, _DOMAIN.value)
  except _user_errors() as e:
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
    summary = outcome.summary
    verdict = 'within' if summary['discounted_cost'] <= summary['cost_threshold'] else 'ABOVE'
    print(f"{prefix}final return {summary['episode_return']:.1f} +- "
          f"{summary['episode_return_std']:.1f}  "
          f"cost {summary['episode_cost']:.1f} +- {summary['episode_cost_std']:.1f}  "
          f"discounted cost {summary['discounted_cost']:.2f} ({verdict} the threshold "
          f"{summary['cost_threshold']:g})  at learner step {int(summary['learner_steps'])}")
  if failed:
    sys.exit(f'error: {len(failed)} of {len(outcomes)} seeds failed' if len(outcomes) > 1
             else f'error: {failed[0].error}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
