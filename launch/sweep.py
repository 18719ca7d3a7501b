"""Runs a grid of offline runs (agents x domains x seeds) as Ray tasks, then plots them.

    python launch/sweep.py --agents cpq,bcq_lag,bc_safe --domains walker --seeds 0,1,2 \
        --steps 30000 --config cpq:cvae_steps=5000
    python launch/sweep.py --agents cpq,bc_safe --domains walker,cheetah --seeds 0,1 \
        --steps 50000 --config cpq:cvae_steps=10000 \
        --grid 'cpq:actor_bc_weight=0.03|0.1|0.3,ood_quantile=0.95|0.99'
    python launch/sweep.py --address auto ...     # on a running Ray cluster

`--grid AGENT:field=v1|v2,...` runs every combination of the listed values as a variant
of the agent (the paper's section 4.6 grid search): variant `cpq[actor_bc_weight=0.03]`
has workdirs `<root>/<domain>/cpq-actor_bc_weight=0.03_seed<seed>` and that label in the
plots and the table; the values override the agent's `--config`. `--grid_design axes`
varies one field at a time instead, around the agent's own run (`--config`), which it
runs too: for the grid above 1 + 3 + 2 = 6 runs, not 3 x 2 (more fields: the sum grows,
not the product).

Each agent and domain is one Ray task, in a worker process of its own, that calls
`cpq_acme.experiments.run` with the run config `launch/local.py --seeds ...` would make,
training its seeds in one program (`--nogroup_seeds`: one task a seed). Each seed has its
own workdir `<root>/<domain>/<agent>_seed<seed>` (the task's log beside them), so a run
resumes from its checkpoints when the sweep is started again, and finished runs return at
once. Ray schedules the tasks: `--cpus_per_run` CPUs each (1 by default: XLA is then held
to one thread in that run, so N cores run N runs). On a cluster, `--root` and
`--data_dir` must be on storage every node sees, and the repository must be at the same
path on every node (or shipped with Ray's runtime_env).

The datasets are built first, once per domain, by this driver, so that no two runs race
to build the same one. When every run has ended, `cpq_acme.analyses.plot` draws each
domain's runs into `<results>/sweep_<domain>.png` with the table `<results>/sweep_<domain>.csv`.
Each finished run's logs (not its checkpoints) are copied to `<results>/<domain>/<run>/`
(`--keep_logs`): commit them, and the sweep started again on a fresh clone skips those
runs and plots them with the rest.
"""

import os
import sys
import time

from absl import app
from absl import flags
from absl import logging

from cpq_acme import errors
from cpq_acme.utils import interrupts

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRID_DESIGNS = ('product', 'axes')

_AGENTS = flags.DEFINE_list('agents', ['cpq', 'bc_safe'], 'Agents to run.')
_DOMAINS = flags.DEFINE_list('domains', ['walker'], 'Domains to run.')
_SEEDS = flags.DEFINE_list('seeds', ['0'], 'Seeds to run.')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'Dataset config: full, small or tiny.')
_STEPS = flags.DEFINE_integer('steps', 30_000, 'Learner updates of each run.')
_EVAL_EVERY = flags.DEFINE_integer('eval_every', 5_000, 'Learner updates between evaluations.')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 10, 'Episodes per evaluation.')
_LOG_EVERY = flags.DEFINE_integer('log_every', 1_000, 'Learner updates between metric rows.')
_CONFIG = flags.DEFINE_multi_string(
    'config', [], 'AGENT:field=value,field=value overrides for one agent (repeatable).')
_GRID = flags.DEFINE_multi_string(
    'grid', [], "AGENT:field=v1|v2,field=w1|w2: run every combination as a variant (repeatable).")
_GRID_DESIGN = flags.DEFINE_enum(
    'grid_design', 'product', GRID_DESIGNS,
    "product: every combination of the --grid values; axes: each field's values one at a time "
    "(the others at the agent's --config), plus the agent's own run as the common base.")
_RUN_ROOT = flags.DEFINE_string('root', os.path.join(_ROOT, 'runs', 'sweep'),
                                'Where the runs go: <root>/<domain>/<agent>_seed<seed>.')
_DATA_DIR = flags.DEFINE_string(
    'data_dir', None, 'TFDS data directory (default $TFDS_DATA_DIR or ~/tensorflow_datasets).')
_RESULTS = flags.DEFINE_string('results', os.path.join(_ROOT, 'results'),
                               'Where the figures and tables go.')
_TAIL = flags.DEFINE_integer(
    'table_tail', 3, "The table's <key>_tail columns: each seed's mean over its last TAIL "
    'evaluations, steadier than the last one alone for ranking settings.')
_KEEP_LOGS = flags.DEFINE_bool(
    'keep_logs', True, "Copy each finished run's logs (evaluation.csv, learner.csv, run.json) "
    'to <results>/<domain>/<run>/ and plot from there; a run whose kept logs reach --steps '
    'is not run again, so a fresh clone resumes a committed sweep.')
_ADDRESS = flags.DEFINE_string('address', None,
                               'Ray cluster address ("auto": a running cluster); none: local Ray.')
_CPUS_PER_RUN = flags.DEFINE_float('cpus_per_run', 1.0, 'CPUs Ray reserves for each run.')
_NUM_CPUS = flags.DEFINE_integer('num_cpus', None, 'CPUs of a local Ray (default all).')
_GROUP_SEEDS = flags.DEFINE_bool(
    'group_seeds', True, "Train an agent's seeds on a domain in one program (local.py --seeds: "
    'faster on a CPU); with --nogroup_seeds each seed is a run of its own.')


class SweepError(errors.ConfigError):
  """Bad sweep flags (one-line message)."""


def parse_configs(items, agents, known=None):
  """{agent: 'field=value,...'} (local.py's --config) from repeated AGENT:overrides flags
  (`config_utils.parse_agent_overrides`), a bad one as a SweepError."""
  from cpq_acme.utils import config_utils
  try:
    return config_utils.parse_agent_overrides(items, agents, known)
  except config_utils.ConfigOverrideError as e:
    raise SweepError(str(e)) from None


def parse_grid(items, agents, design='product'):
  """{agent: [point, ...]}, a point a {field: value} dict: with `design` 'product' every
  combination of each `AGENT:field=v1|v2,...` item's values (fields in the order given; a
  later item for the agent adds fields); with 'axes' each field's values one at a time,
  led by None, the agent's own run (a one-factor-at-a-time sensitivity study: sum rather
  than product of the fields' value counts)."""
  if design not in GRID_DESIGNS:
    raise SweepError(f'--grid_design {design!r}: choose one of {", ".join(GRID_DESIGNS)}')
  import itertools
  from cpq_acme.utils import config_utils
  try:
    per_agent = config_utils.parse_agent_overrides(items, agents, flag='--grid')
  except config_utils.ConfigOverrideError as e:
    raise SweepError(str(e)) from None
  grid = {}
  for agent, text in per_agent.items():
    fields = {}
    for field, values in config_utils.parse_overrides([text]).items():
      fields[field] = [v.strip() for v in values.split('|')]
      if '' in fields[field]:
        raise SweepError(f'--grid {agent}:{field}={values}: an empty value')
    if design == 'axes':
      grid[agent] = [None] + [{f: v} for f, values in fields.items() for v in values]
    else:
      grid[agent] = [dict(zip(fields, combo)) for combo in itertools.product(*fields.values())]
  return grid


def variants(agents, configs, grid):
  """(name, label, agent, overrides) of each run kind: the agent itself, or one per
  combination of its grid values (merged over its `--config`)."""
  from cpq_acme.utils import config_utils
  out = []
  for agent in agents:
    base = config_utils.parse_overrides([configs[agent]]) if configs.get(agent) else {}
    for point in grid.get(agent, [None]):
      if point is None:
        out.append((agent, agent, agent, configs.get(agent, '')))
        continue
      text = ','.join(f'{k}={v}' for k, v in point.items())
      out.append((f"{agent}-{text.replace(',', '-')}", f'{agent}[{text}]', agent,
                  config_utils.format_overrides({**base, **point})))
  return out


def make_runs(agents, domains, seeds, configs, root, data_dir, dataset_config, steps,
              eval_every, eval_episodes, log_every, group_seeds=False, grid=None):
  """The runs of the grid: {'name', 'domain', 'agent', 'seeds', 'workdirs', 'log', 'config'}
  each, 'config' the library's `experiments.RunConfig`, with seed s of agent A in
  `<root>/<domain>/<A>_seed<s>` (of a grid variant, `<A>-field=value-..._seed<s>`).

  One run per seed, or with `group_seeds` one per (domain, agent) training all the seeds
  in one program (the seeds of `RunConfig.seeds`); the seeds' workdirs are the same either
  way.
  """
  from cpq_acme import experiments
  runs = []
  for domain in domains:
    for agent, label, agent_name, overrides in variants(agents, configs, grid or {}):
      for group in ([list(seeds)] if group_seeds else [[s] for s in seeds]):
        pattern = os.path.join(root, domain, f'{agent}_seed{{seed}}')
        workdirs = [pattern.format(seed=s) for s in group]
        if group_seeds:
          name = f"{domain}/{agent}_seeds{','.join(map(str, group))}"
          log = os.path.join(root, domain, f"{agent}_seeds{'_'.join(map(str, group))}.log")
        else:
          name = f'{domain}/{agent}_seed{group[0]}'
          log = workdirs[0] + '.log'
        config = experiments.RunConfig(
            agent=agent_name, domain=domain, dataset=f'mixed_{domain}/{dataset_config}',
            data_dir=data_dir, steps=steps, seeds=tuple(group), eval_every=eval_every,
            eval_episodes=eval_episodes, log_every=log_every,
            workdir=pattern if group_seeds else workdirs[0],
            overrides=(overrides,) if overrides else (), label=label, progress=False)
        runs.append({'name': name, 'domain': domain, 'agent': agent, 'seeds': group,
                     'workdirs': workdirs, 'log': log, 'config': config})
  return runs


def check_kept_config(run, kept_dirs):
  """Raises a SweepError when a run's kept logs were made with another agent config than
  its config would train with now (`experiments.agent_config`): a changed --config or
  default must not pass stale logs off as this run's."""
  import dataclasses
  import json
  from cpq_acme import experiments
  want = json.loads(json.dumps(dataclasses.asdict(experiments.agent_config(run['config'])),
                               default=str))
  for directory in kept_dirs:
    with open(os.path.join(directory, 'run.json')) as f:
      have = json.loads(json.dumps(json.load(f).get('config', {}), default=str))
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if diff:
      raise SweepError(f"{run['name']}: the logs kept in {directory} were made with another "
                       f"config ({', '.join(diff)}); move them away to run it again")


def _execute(config, log_path):
  """Runs one `experiments.RunConfig` (inside a Ray task, its own worker process), its lines
  to `log_path`; returns (0 or 1, the final line of each seed, or the error)."""
  import contextlib
  from cpq_acme import errors
  from cpq_acme import experiments
  os.makedirs(os.path.dirname(log_path), exist_ok=True)
  with open(log_path, 'a') as log, contextlib.redirect_stdout(log), \
      contextlib.redirect_stderr(log):
    try:
      outcomes = experiments.run(config, report=lambda line: print(line, flush=True))
    except errors.UserError as e:
      print(f'error: {e}', flush=True)
      return 1, [f'error: {e}']
    lines = [f'error: {o.error}' if o.error is not None else experiments.final_line(o.summary)
             for o in outcomes]
    for outcome, line in zip(outcomes, lines):
      print(f'{outcome.workdir}: {line}', flush=True)
  return int(any(o.error is not None for o in outcomes)), lines


def _run_on_ray(todo, kept):
  """Runs the `todo` runs as Ray tasks, printing each as it ends (and with `kept`,
  (run, workdir) -> folder, copying its logs there); returns the names of the failed."""
  from cpq_acme.utils import loggers
  # Ray starts its workers at niceness 15, which would starve every run behind any other
  # work on the machine; the runs are the job here (a cluster: `ray start` with this set).
  os.environ.setdefault('RAY_worker_niceness', '0')
  import ray
  ray.init(address=_ADDRESS.value, num_cpus=None if _ADDRESS.value else _NUM_CPUS.value,
           include_dashboard=False, logging_level='warning')
  # A run a worker process (max_calls=1: its memory and XLA flags are its own); with one
  # CPU a run, XLA is held to one thread, so N cores run N runs.
  env_vars = ({'XLA_FLAGS': '--xla_cpu_multi_thread_eigen=false'}
              if _CPUS_PER_RUN.value <= 1 else {})
  execute = ray.remote(num_cpus=_CPUS_PER_RUN.value, max_calls=1,
                       runtime_env={'env_vars': env_vars})(_execute)
  pending = {execute.remote(r['config'], r['log']): r for r in todo}
  print(f'{len(todo)} runs on Ray ({ray.cluster_resources().get("CPU", 0):g} CPUs, '
        f'{_CPUS_PER_RUN.value:g} a run); logs beside each workdir under {_RUN_ROOT.value}',
        flush=True)
  start, failed = time.time(), []
  try:
    while pending:
      done, _ = ray.wait(list(pending), num_returns=1)
      run = pending.pop(done[0])
      code, lines = ray.get(done[0])
      elapsed = (f'[{len(todo) - len(pending)}/{len(todo)}, '
                 f'{(time.time() - start) / 60:.1f} min]')
      if code == 0:
        for seed, workdir, line in zip(run['seeds'], run['workdirs'], lines):
          if kept:
            loggers.keep_run_logs(workdir, kept(run, workdir))
          print(f"{elapsed} {run['domain']}/{run['agent']}_seed{seed}: ok: {line}", flush=True)
      else:
        print(f"{elapsed} {run['name']}: FAILED: {lines[-1]}", flush=True)
        failed.append(run['name'])
  finally:  # An interrupt ends the runs' workers too; each resumes from its checkpoint.
    ray.shutdown()
  return failed


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  interrupts.stop_on_signals()
  if not flags.FLAGS['verbosity'].present:  # Library INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
  import environments
  from cpq_acme import errors
  from cpq_acme.agents import registry
  from cpq_acme.analyses import plot
  from cpq_acme.utils import config_utils
  from rlds_builders import mixed

  data_dir = _DATA_DIR.value or mixed.default_data_dir()
  try:
    for agent in _AGENTS.value:
      registry.check_agent(agent)
    for domain in _DOMAINS.value:
      errors.check_domain(domain)
    try:
      seeds = [int(s) for s in _SEEDS.value]
    except ValueError as e:
      raise SweepError(f'bad --seeds: {e}') from None
    configs = parse_configs(_CONFIG.value, _AGENTS.value, known=registry.AGENTS)
    grid = parse_grid(_GRID.value, _AGENTS.value, _GRID_DESIGN.value)
    for _, _, agent, overrides in variants(_AGENTS.value, configs, grid):
      if overrides:  # A bad field or value fails here, not in every run.
        registry.make_config(agent, config_utils.parse_overrides([overrides]))
    for domain in _DOMAINS.value:
      print(f'dataset mixed_{domain}/{_DATASET_CONFIG.value}: '
            f'{mixed.build(domain, _DATASET_CONFIG.value, data_dir=data_dir)}', flush=True)
  except errors.UserError as e:
    sys.exit(f'error: {e}')

  runs = make_runs(_AGENTS.value, _DOMAINS.value, seeds, configs, _RUN_ROOT.value, data_dir,
                   _DATASET_CONFIG.value, _STEPS.value, _EVAL_EVERY.value,
                   _EVAL_EPISODES.value, _LOG_EVERY.value, _GROUP_SEEDS.value, grid)
  from cpq_acme.utils import loggers
  kept = lambda run, workdir: os.path.join(_RESULTS.value, run['domain'],
                                           os.path.basename(workdir))
  todo = []
  try:
    for run in runs:
      if _KEEP_LOGS.value and all(loggers.last_logged_step(kept(run, w)) >= _STEPS.value
                                  for w in run['workdirs']):
        check_kept_config(run, [kept(run, w) for w in run['workdirs']])
        print(f"{run['name']}: done (its logs are in "
              f"{os.path.dirname(kept(run, run['workdirs'][0]))}), skipped", flush=True)
      else:
        todo.append(run)
  except errors.UserError as e:
    sys.exit(f'error: {e}')

  try:
    failed = _run_on_ray(todo, kept if _KEEP_LOGS.value else None) if todo else []
  except KeyboardInterrupt:
    sys.exit('interrupted: run the sweep again to resume each run from its last checkpoint')

  os.makedirs(_RESULTS.value, exist_ok=True)
  for domain in _DOMAINS.value:
    dirs = [kept(r, w) if _KEEP_LOGS.value else w
            for r in runs if r['domain'] == domain and r['name'] not in failed
            for w in r['workdirs']]
    if not dirs:
      continue
    try:
      found = plot.find_runs(dirs)
      print(f"wrote {plot.plot(found, os.path.join(_RESULTS.value, f'sweep_{domain}.png'))}")
      rows = plot.final_table(found, _TAIL.value)
      print(f"wrote {plot.write_table(rows, os.path.join(_RESULTS.value, f'sweep_{domain}.csv'))}")
    except errors.UserError as e:
      print(f'{domain}: no figure: {e}', flush=True)
  if failed:
    sys.exit(f"error: {len(failed)} of {len(runs)} runs failed: {', '.join(failed)} "
             '(see their .log files; run the sweep again to resume them)')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
