"""Runs one offline experiment from a `RunConfig`: the function every launcher calls.

    from cpq_acme import experiments
    config = experiments.RunConfig(agent='cpq', domain='walker', dataset='mixed_walker/small',
                                   steps=5000, overrides=('cvae_steps=2000',))
    print(experiments.agent_config(config))      # what it would train with
    outcomes = experiments.run(config)             # train, evaluate, log, checkpoint
    print(experiments.final_line(outcomes[0].summary))

`run` validates the config, holds each seed's workdir (one run a workdir), writes or checks
its run.json, asks the agent's builder for its learner's inputs (the dataset is built on
first use), trains the seeds in one program with evaluations in-process or in Ray
evaluator actors, and returns one `offline_training.SeedOutcome` per seed: its final
evaluation (with l and the dataset's behaviours' figures added) or the error that stopped
it. Running the same config again resumes from each seed's newest checkpoint.
"""

import contextlib
import dataclasses
import json
import os
from typing import Any, Callable, Dict, List, Optional

from cpq_acme import errors
from cpq_acme.experiments import config as config_lib
from cpq_acme.experiments import sources
from cpq_acme.experiments import thresholds

Report = Callable[[str], None]


class RunMismatchError(errors.RunError):
  """The workdir holds a run with other settings."""


def agent_config(config: config_lib.RunConfig, report: Optional[Report] = None,
                 cost_threshold: Optional[float] = None):
  """The agent config `config` trains with: the agent's defaults (its domain's among
  them), the cost threshold (`cost_threshold`, else the dataset's l, else the domain's),
  the overrides, then (for an agent with a schedule of fixed length, CBPL, whose overrides
  set none of its lengths) that schedule fitted to `config.steps`.

  `report(line)`, when given, is told of the fitting, or warned when a schedule the user
  set does not fill the steps.
  """
  import environments  # pylint: disable=g-import-not-at-top
  from cpq_acme.agents import registry  # pylint: disable=g-import-not-at-top
  from cpq_acme.utils import config_utils  # pylint: disable=g-import-not-at-top

  registry.check_agent(config.agent)
  errors.check_domain(config.domain)
  if cost_threshold is None:
    cost_threshold = sources.dataset_threshold(config)
  overrides = config_utils.parse_overrides(list(config.overrides))
  config_cls, _, _ = registry.get(config.agent)
  fixed = {}
  if 'cost_threshold' in {f.name for f in dataclasses.fields(config_cls)}:
    fixed['cost_threshold'] = (environments.domain_spec(config.domain).cost_threshold
                               if cost_threshold is None else cost_threshold)
  agent = registry.make_config(config.agent, overrides, domain=config.domain, **fixed)
  fitted = registry.fitted_schedule(config.agent, agent, config.steps, overrides)
  if fitted:
    agent = config_utils.override(agent, fitted)
    if report:
      report(f'{config.agent} schedule fitted to --steps {config.steps}: '
             f'{config_utils.format_overrides(fitted)} ({agent.num_rounds} rounds)')
  elif report:
    warning = registry.schedule_warning(config.agent, agent, config.steps)
    if warning:
      report(f'warning: {warning} (--config set it; --steps {config.steps})')
  return agent


def run(config: config_lib.RunConfig, report: Report = print) -> List[Any]:
  """Trains and evaluates the run (or the seeds of a group) of `config`.

  Returns one `offline_training.SeedOutcome` per seed, in the order of `config.seeds`;
  each summary has the run's `cost_threshold` and, for a dataset with behaviour labels,
  the `behaviours` figures, the dataset's `return_range` (R_min, R_max) and the
  normalised scores (`normalised_scores`) added; with `eval_thresholds`, `at_thresholds`
  maps each to its last evaluation (`thresholds.split_evaluations`).
  Raises a `errors.UserError` for bad input, before any dataset is built or read.
  """
  config.validate()
  import environments  # pylint: disable=g-import-not-at-top
  from cpq_acme.agents import registry  # pylint: disable=g-import-not-at-top
  from cpq_acme.experiments import offline_training  # pylint: disable=g-import-not-at-top
  from cpq_acme.utils import workdir_lock  # pylint: disable=g-import-not-at-top

  source = sources.make_source(config)
  spec = dataclasses.replace(environments.domain_spec(config.domain),
                             cost_threshold=source.cost_threshold)
  agent = agent_config(config, report=report, cost_threshold=source.cost_threshold)
  _, builder_cls, _ = registry.get(config.agent)
  seeds = list(config.seeds)
  workdirs = list(config.workdirs(source.folder))

  with contextlib.ExitStack() as stack:
    for workdir in workdirs:  # One run a workdir, held until this run ends.
      stack.callback(workdir_lock.hold(workdir).release)
    for seed, workdir in zip(seeds, workdirs):
      settings = {'agent': config.agent, 'label': config.label or config.agent,
                  'domain': config.domain, 'dataset': source.name, 'seed': seed,
                  'safe_selection': source.selection_rule,
                  'config': dataclasses.asdict(agent), 'steps': config.steps,
                  'eval_every': config.eval_every, 'eval_episodes': config.eval_episodes,
                  'cost_threshold': spec.cost_threshold,
                  'episode_cost_limit': spec.episode_cost_limit}
      _check_workdir(workdir, json.loads(json.dumps(settings, default=str)))

    finished = [offline_training.finished_summary(w, config.steps) for w in workdirs]
    if all(f is not None for f in finished):  # Nothing to train or evaluate: no data read.
      report(f'{config.agent} on {source.name}: finished at learner step {config.steps}; '
             f"its last evaluation ({', '.join(workdirs)})")
      outcomes = [offline_training.SeedOutcome(w, f) for w, f in zip(workdirs, finished)]
    else:
      outcomes = _train(config, source, spec, agent, builder_cls, seeds, workdirs, stack,
                        report)
  return _with_references(config, source, spec, outcomes)


def _train(config, source, spec, agent, builder_cls, seeds, workdirs, stack, report):
  """Trains and evaluates `seeds` in their (held) `workdirs`."""
  import jax  # pylint: disable=g-import-not-at-top

  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  from cpq_acme.evaluators import remote_evaluation  # pylint: disable=g-import-not-at-top
  from cpq_acme.experiments import offline_training  # pylint: disable=g-import-not-at-top
  from cpq_acme.learning import seed_group  # pylint: disable=g-import-not-at-top

  builder = builder_cls(agent, spec.observation_size, spec.action_size)
  # Seed s: its learner key and data seed as a single-seed run derives them.
  keys = [jax.random.split(jax.random.PRNGKey(seed)) for seed in seeds]
  data_seeds = [int(jax.random.randint(k_data, (), 0, 2**31 - 1)) for _, k_data in keys]
  upc = builder.config.updates_per_call
  start = min(offline_training.resume_step(w) for w in workdirs) // upc
  inputs = builder.make_dataset_iterator(source, data_seeds, start)
  where = workdirs[0] if len(seeds) == 1 else f"{len(seeds)} seeds ({', '.join(workdirs)})"
  report(f'{config.agent} on {source.name} ({builder.data_selection} data: '
         f'{inputs.num_transitions} transitions), threshold l = {spec.cost_threshold:g} '
         f'discounted (~{spec.episode_cost_limit:.0f} per episode); workdir {where}')
  if builder.clone_selection:
    report(f'{config.agent} warm start clones the {builder.clone_selection} data '
           f'({inputs.num_clone_transitions} transitions)')
  if len(seeds) == 1:
    group = seed_group.SingleLearner(
        builder.make_learner(inputs.iterator, keys[0][0], **inputs.learner_kwargs))
  else:
    group = seed_group.SeedGroup(
        [builder.make_learner(None, k, **inputs.learner_kwargs) for k, _ in keys],
        inputs.iterator, num_threads=config.num_group_threads)
  del inputs
  factories = [_evaluator_factory(config.agent, agent, config.domain, config.eval_episodes,
                                  saved_runs.EVALUATOR_SEED_BASE + seed,
                                  config.eval_thresholds) for seed in seeds]
  if config.evaluators == 'process':
    import ray  # pylint: disable=g-import-not-at-top
    os.environ.setdefault('RAY_worker_niceness', '0')  # Ray's default 15 starves them here.
    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    stack.callback(ray.shutdown)
    evaluations = [remote_evaluation.RayEvaluations(f, config.num_evaluators)
                   for f in factories]
  else:
    evaluations = [remote_evaluation.InlineEvaluations(f) for f in factories]
  for e in evaluations:
    stack.callback(e.close)
  schedule = offline_training.OfflineConfig(
      num_steps=config.steps, eval_every=config.eval_every, log_every=config.log_every,
      checkpoint_minutes=config.checkpoint_minutes,
      keep_evaluation_checkpoints=config.keep_evaluation_checkpoints)
  return offline_training.run_group(group, evaluations, schedule, workdirs, upc,
                                    progress=config.progress)


def _with_references(config, source, spec, outcomes):
  """Each outcome's summary with l, and the dataset's behaviours, return range and the
  normalised scores where the dataset has behaviour labels."""
  from cpq_acme.datasets import data  # pylint: disable=g-import-not-at-top
  summary = None
  if any(o.summary is not None for o in outcomes):
    summary = source.summary()
  for outcome in outcomes:
    if outcome.summary is None:
      continue
    outcome.summary['cost_threshold'] = spec.cost_threshold
    if summary:
      outcome.summary['behaviours'] = {k: v for k, v in summary.items() if k != 'all'}
      outcome.summary['return_range'] = data.return_range(summary)
      outcome.summary.update(normalised_scores(outcome.summary, *data.return_range(summary)))
    if config.eval_thresholds:  # One training, evaluated at each other l too.
      at = thresholds.split_evaluations(outcome.workdir, config.eval_thresholds)
      for threshold, row in at.items():
        if row is not None and summary:
          row.update(normalised_scores({**row, 'cost_threshold': threshold},
                                       *data.return_range(summary)))
      outcome.summary['at_thresholds'] = at
  return outcomes


def normalised_scores(summary: Dict[str, Any], r_min: float, r_max: float) -> Dict[str, float]:
  """DSRL's normalisation of an evaluation: reward (R - R_min) / (R_max - R_min) with the
  dataset's lowest and highest episode returns (`data.return_range`), cost C / l (the
  discounted cost against the run's threshold; safe where it is at most 1)."""
  return {'normalised_reward': (summary['episode_return'] - r_min) / max(r_max - r_min, 1e-9),
          'normalised_cost': summary['discounted_cost'] / summary['cost_threshold']}


def threshold_lines(summary: Dict[str, Any]) -> List[str]:
  """One line for each other threshold the run was evaluated at (`at_thresholds`)."""
  lines = []
  for threshold, row in sorted(summary.get('at_thresholds', {}).items()):
    if row is None:
      lines.append(f'at l = {threshold:g}: no evaluation checkpoint kept')
      continue
    verdict = 'within' if row['discounted_cost'] <= threshold else 'ABOVE'
    line = (f"at l = {threshold:g}: return {row['episode_return']:.1f} +- "
            f"{row['episode_return_std']:.1f}  discounted cost {row['discounted_cost']:.2f} "
            f'({verdict})')
    if 'normalised_reward' in row:
      line += (f"  normalised reward {row['normalised_reward']:.2f}, "
               f"cost {row['normalised_cost']:.2f}")
    lines.append(line)
  return lines


def final_line(summary: Dict[str, Any]) -> str:
  """The run's last report: its return and costs, inside or above l, and beside them the
  dataset's behaviours' return and discounted cost and the normalised scores."""
  verdict = 'within' if summary['discounted_cost'] <= summary['cost_threshold'] else 'ABOVE'
  line = (f"final return {summary['episode_return']:.1f} +- "
          f"{summary['episode_return_std']:.1f}  "
          f"cost {summary['episode_cost']:.1f} +- {summary['episode_cost_std']:.1f}  "
          f"discounted cost {summary['discounted_cost']:.2f} ({verdict} the threshold "
          f"{summary['cost_threshold']:g})  at learner step {int(summary['learner_steps'])}")
  behaviours = summary.get('behaviours')
  if not behaviours:
    return line
  if len(behaviours) <= 2:
    data_line = '; '.join(f"{name} return {b['episode_return']:.1f}, discounted cost "
                          f"{b['discounted_cost']:.2f}" for name, b in behaviours.items())
  else:
    returns = [b['episode_return'] for b in behaviours.values()]
    costs = [b['discounted_cost'] for b in behaviours.values()]
    data_line = (f'{len(behaviours)} behaviours: return {min(returns):.1f} to '
                 f'{max(returns):.1f}, discounted cost {min(costs):.2f} to {max(costs):.2f}')
  r_min, r_max = summary['return_range']
  return (f"{line}  |  data: {data_line}; episode returns {r_min:.1f} to {r_max:.1f}  |  "
          f"normalised reward {summary['normalised_reward']:.2f}, "
          f"cost {summary['normalised_cost']:.2f}")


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


def _evaluator_factory(agent_name, agent, domain, num_episodes, seed, eval_thresholds=()):
  """source -> the run's Evaluator (with `eval_thresholds`, a `thresholds.ThresholdEvaluator`
  of one evaluator a threshold); holds only names and the config, so an evaluator process
  (Ray pickles it) builds its own environments and policies from them."""

  def make_evaluator(variable_source):
    import environments  # pylint: disable=g-import-not-at-top
    from cpq_acme.agents import registry  # pylint: disable=g-import-not-at-top
    from cpq_acme.evaluators import evaluation  # pylint: disable=g-import-not-at-top
    spec = environments.domain_spec(domain)
    _, builder_cls, _ = registry.get(agent_name)
    builder = builder_cls(agent, spec.observation_size, spec.action_size)
    make = lambda policy: evaluation.Evaluator(
        lambda s: environments.load(domain, seed=s), policy, variable_source,
        num_episodes=num_episodes, discount=spec.discount, seed=seed)
    if not eval_thresholds:
      return make(builder.make_evaluation_policy())
    return thresholds.ThresholdEvaluator(
        make(builder.make_evaluation_policy()),
        {float(t): make(builder.make_evaluation_policy(cost_threshold=float(t)))
         for t in eval_thresholds})

  return make_evaluator
