"""The paper's experiment: agents x mixed datasets x seeds, resumable from a fresh clone.

    python launch/experiment.py --plan                 # the grid, its budget, what is done
    nohup python launch/experiment.py > runs/experiment.log 2>&1 &     # run what is left
    python launch/experiment.py --report               # figures and table from the results
    python launch/experiment.py --agents cpq,bc_safe --domains walker   # a part of the grid

A *group* is one agent on one domain with all its seeds. It trains as one program, in
this process (`cpq_acme.experiments.run` of seeds 0,1,2, vmapped: what `launch/local.py
--seeds 0,1,2` runs; its lines go to `runs/experiment/<domain>/<agent>_seeds0_1_2.log`), or, where that program's estimate
exceeds --max_hours_per_run, as several programs of fewer seeds (BCQ-L and BEAR-L: seeds
0,1 then 2), so that each run fits a working session; a seed trained in a smaller program
is the same run as in the group (the run derives each seed's keys alone). Runs go one
after another, each seed in `runs/experiment/<domain>/<agent>_seed<s>` (resuming from its
checkpoints if it was stopped). When a run finishes, its logs (evaluation.csv,
learner.csv, run.json of every seed) are copied to
`results/experiment/<domain>/<agent>_seed<s>/` and its seeds are written to the ledger
`results/experiment/ledger.csv`, with the wall time of the call that finished it (a run
resumed over several calls has its own training time in learner.csv, `learner_walltime`). Those are committed, so a second
call, on this machine or a fresh clone, skips every seed the ledger holds and runs the
rest: a run done is never done again. `--hours` starts a run only if its estimate ends
within that many hours, so a call can be fitted to the time a session has left.

The estimates start from a speed table measured on one machine (`run_hours`). Each seed's
learner.csv logs `learner_walltime`, so `--plan` and `--hours` read the speed of the runs
under --runs (those under way and those finished on this machine): a run under way is
timed by its own speed, and the runs not started by the table scaled to the measured speed.

`--report` draws, from the committed logs only (and each dataset's references, its
behaviour policies' mean returns and its lowest and highest episode return, read from the
datasets once and kept in `results/experiment/references.csv`), one figure per domain in the style of
the paper's Figure 1 (return and discounted cost against learner steps, mean +- 1 std
over seeds; BC-Safe dashed magenta, l dashed black) and one with all domains side by
side, and writes `results/table.{md,csv}`: per agent and domain the final return,
episode cost and discounted cost (mean +- std over seeds), whether the constraint holds
(for the mean, and how many seeds' final cost is inside l), and DSRL-style normalised
scores: reward (R - R_min) / (R_max - R_min) with the dataset's lowest and highest
episode return as R_min and R_max (DSRL's references), cost C / l. The curves swing (a multiplier's cycle, a policy that just
moved), so the table also has *steady* columns: each seed's mean return and discounted
cost over its evaluations from --steady_from of the run on (from 40k of 100k), mean +- std
over seeds, how many of those evaluations (seeds x evaluations) are inside l, and how
many are inside l *and* earn at least the floor: BC-Safe's final return plus a tenth of the
two behaviours' return span, the test of the paper's claim that CPQ earns more than the
safe behaviour's clone while it keeps the constraint.
"""

import csv
import os
import statistics
import sys
import time

from absl import app
from absl import flags

from cpq_acme import errors

from cpq_acme.agents import registry

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AGENTS = registry.AGENTS
DOMAINS = ('hopper', 'cheetah', 'walker')
LEDGER_FIELDS = ('domain', 'agent', 'seeds', 'steps', 'dataset', 'finished', 'wall_seconds')

_AGENTS = flags.DEFINE_list('agents', list(AGENTS), 'Agents of the grid.')
_DOMAINS = flags.DEFINE_list('domains', list(DOMAINS), 'Domains of the grid.')
_SEEDS = flags.DEFINE_list('seeds', ['0', '1', '2'], 'Seeds of every group.')
_STEPS = flags.DEFINE_integer('steps', 100_000, 'Learner updates of every run (OSRL: 100k; '
                              'the paper: 0.5M).')
_EVAL_EVERY = flags.DEFINE_integer('eval_every', 5_000, 'Updates between evaluations (the paper).')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 10, 'Episodes per evaluation (the paper).')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'full or small.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data directory.')
_RUNS = flags.DEFINE_string('runs', os.path.join(_ROOT, 'runs', 'experiment'), 'Workdirs.')
_RESULTS = flags.DEFINE_string('results', os.path.join(_ROOT, 'results', 'experiment'),
                               'Committed logs and the ledger.')
_TABLE = flags.DEFINE_string('table_prefix', os.path.join(_ROOT, 'results', 'table'),
                             'The table, without extension (.md and .csv are written).')
_CONFIG = flags.DEFINE_multi_string('config', [], 'AGENT:field=value,... overrides.')
_KEEP_EVALUATION_CHECKPOINTS = flags.DEFINE_bool(
    'keep_evaluation_checkpoints', False,
    'Runs keep every evaluation\'s checkpoint (local.py --keep_evaluation_checkpoints).')
_STEADY_FROM = flags.DEFINE_float(
    'steady_from', 0.4, "The report's steady columns average each seed's evaluations from "
    'this fraction of the run on (0.4: from 40k of 100k updates), where the curves swing.')
_PLAN = flags.DEFINE_bool('plan', False, 'Print the grid, its estimated cost and the ledger.')
_REPORT = flags.DEFINE_bool('report', False, 'Only draw the figures and write the table.')
_MAX_GROUPS = flags.DEFINE_integer('max_groups', None, 'Stop after this many runs.')
_MAX_HOURS = flags.DEFINE_float(
    'max_hours_per_run', 2.25, 'Split a group whose one program would take longer than this '
    '(the estimate of --plan) into programs of fewer seeds.')
_HOURS = flags.DEFINE_float(
    'hours', None, 'Start a run only if its estimate ends within this many hours of the '
    'call\'s start (default: no limit).')


class ExperimentError(errors.ConfigError):
  """Bad flags or results (one-line message)."""


def read_ledger(path):
  """{(domain, agent): {seed: row}} of the seeds done (a row is one finished run)."""
  ledger = {}
  if os.path.exists(path):
    with open(path, newline='') as f:
      for row in csv.DictReader(f):
        seeds = ledger.setdefault((row['domain'], row['agent']), {})
        seeds.update({int(seed): row for seed in row['seeds'].split()})
  return ledger


def seeds_to_run(ledger, domain, agent, seeds):
  """The seeds of the group that the ledger does not hold, in order."""
  done = ledger.get((domain, agent), {})
  return [seed for seed in seeds if seed not in done]


def append_ledger(path, row):
  from cpq_acme.utils import loggers
  loggers.append_row(path, LEDGER_FIELDS, row)


def group_config(domain, agent, seeds, workdir_pattern, data_dir, configs):
  """The library's run config of one program of the group's `seeds`."""
  from cpq_acme import experiments
  return experiments.RunConfig(
      agent=agent, domain=domain, dataset=f'mixed_{domain}/{_DATASET_CONFIG.value}',
      data_dir=data_dir, steps=_STEPS.value, seeds=tuple(seeds), eval_every=_EVAL_EVERY.value,
      eval_episodes=_EVAL_EPISODES.value, workdir=workdir_pattern,
      overrides=(configs[agent],) if configs.get(agent) else (),
      keep_evaluation_checkpoints=_KEEP_EVALUATION_CHECKPOINTS.value, progress=False)


def _parse_configs(items, agents):
  from cpq_acme.utils import config_utils
  try:
    return config_utils.parse_agent_overrides(items, agents, known=AGENTS)
  except config_utils.ConfigOverrideError as e:
    raise ExperimentError(str(e)) from None


def run_hours(agent, num_seeds, steps):
  """Hours of one program of `num_seeds` seeds on this machine: a group of seeds runs at
  ~1.3x one seed's speed, and an evaluation episode takes ~1 s (0.8-1.3 s in the BC
  groups of the ledger, whose learning is a few minutes). Pessimistic for CPQ, whose
  CVAE phase is cheaper than its updates (its groups took 54-65 min against ~1.6 h)."""
  speedup = 1.0 if num_seeds == 1 else 1.3
  learning = num_seeds * steps / (speedup * registry.updates_per_second(agent))
  evaluation = num_seeds * (steps // _EVAL_EVERY.value + 1) * _EVAL_EPISODES.value * 1.0
  return (learning + evaluation) / 3600.0


def measured_progress(workdir, window=10):
  """(learner steps, updates/s of the seed) from `workdir/learner.csv`, the rate over its
  last `window` rows that carry learner_walltime (a run's speed where it trained, evaluations
  and checkpoints included); None if the run has no such log or fewer than two rows."""
  path = os.path.join(workdir, 'learner.csv')
  if not os.path.exists(path):
    return None
  try:
    with open(path, newline='') as f:
      rows = [(float(r['learner_steps']), float(r['learner_walltime']))
              for r in csv.DictReader(f) if r.get('learner_walltime')]
  except (KeyError, ValueError, csv.Error):  # Not a learner log of this suite: no speed.
    return None
  rows = rows[-window:]
  if len(rows) < 2 or rows[-1][1] <= rows[0][1]:
    return None
  (first_step, first_time), (last_step, last_time) = rows[0], rows[-1]
  return int(last_step), (last_step - first_step) / (last_time - first_time)


def program_progress(agent, seeds, pattern):
  """(learner steps, updates/s of each seed) of one program of `seeds` from their workdirs
  (`pattern` with {seed}); the seeds train in lock-step, so the slowest seed's figures."""
  measured = [measured_progress(pattern.format(seed=seed)) for seed in seeds]
  if not measured or None in measured:
    return None
  return min(m[0] for m in measured), min(m[1] for m in measured)


def speed_factor(programs, steps):
  """This machine's speed as a multiple of `run_hours`' speed table: the median, over the
  programs of this machine's workdirs that log learner_walltime, of their measured speed over
  the table's (1.0 where none does). `programs` are (agent, seeds, progress) triples."""
  ratios = [progress[1] * run_hours(agent, len(seeds), steps) * 3600 / steps
            for agent, seeds, progress in programs if progress is not None]
  return statistics.median(ratios) if ratios else 1.0


def hours_to_go(agent, seeds, steps, progress, factor):
  """Hours left of one program: from its measured speed where it has one, else the speed
  table's estimate scaled by `factor`."""
  if progress is not None:
    return max(steps - progress[0], 0) / progress[1] / 3600
  return run_hours(agent, len(seeds), steps) / factor


def plan_runs(agent, seeds, steps, max_hours):
  """The seeds in programs of the most seeds whose estimate is within `max_hours` (one at
  least): [[0, 1, 2]] for CPQ, [[0, 1], [2]] for BCQ-L at 100k updates."""
  size = max([n for n in range(1, len(seeds) + 1) if run_hours(agent, n, steps) <= max_hours],
             default=1)
  return [seeds[i:i + size] for i in range(0, len(seeds), size)]


def estimate_hours(agents, domains, seeds, steps):
  """Hours of the grid on this machine, its groups split as `plan_runs` splits them."""
  return len(domains) * sum(run_hours(agent, len(run), steps) for agent in agents
                            for run in plan_runs(agent, seeds, steps, _MAX_HOURS.value))


def run_grid(agents, domains, seeds, configs):
  ledger_path = os.path.join(_RESULTS.value, 'ledger.csv')
  ledger = read_ledger(ledger_path)
  done = 0
  call_start = time.time()
  for domain in domains:
    for agent in agents:
      todo = seeds_to_run(ledger, domain, agent, seeds)
      if not todo:
        finished = sorted({row['finished'] for row in ledger[(domain, agent)].values()})
        print(f'{domain}/{agent}: done ({", ".join(finished)}), skipped', flush=True)
        continue
      for run in plan_runs(agent, todo, _STEPS.value, _MAX_HOURS.value):
        if _MAX_GROUPS.value is not None and done >= _MAX_GROUPS.value:
          return
        progress = program_progress(agent, run, _pattern(domain, agent))
        hours = hours_to_go(agent, run, _STEPS.value, progress,
                            speed_factor(_machine_programs(domains, agents, seeds, ledger),
                                         _STEPS.value))
        if _HOURS.value is not None and (time.time() - call_start) / 3600 + hours > _HOURS.value:
          print(f'{domain}/{agent}: seeds {run} (~{hours:.1f} h) would not end within '
                f'--hours {_HOURS.value:g}; stopping here', flush=True)
          return
        _run(domain, agent, run, configs, ledger_path)
        done += 1


def _pattern(domain, agent):
  """The workdir of each seed of a group, with {seed}."""
  return os.path.join(_RUNS.value, domain, f'{agent}_seed{{seed}}')


def _machine_programs(domains, agents, seeds, ledger):
  """(agent, seeds, progress) of every program with workdirs under --runs: the ledger's
  finished programs and the first program still to run of each group."""
  programs = []
  for domain in domains:
    for agent in agents:
      done = ledger.get((domain, agent), {})
      finished = {row['seeds'] for row in done.values()}
      seeds_of = [[int(s) for s in seeds.split()] for seeds in sorted(finished)]
      todo = seeds_to_run(ledger, domain, agent, seeds)
      seeds_of += plan_runs(agent, todo, _STEPS.value, _MAX_HOURS.value)[:1] if todo else []
      programs += [(agent, run, program_progress(agent, run, _pattern(domain, agent)))
                   for run in seeds_of]
  return programs


def _run(domain, agent, seeds, configs, ledger_path):
  """Trains one program of the group's seeds in this process (`cpq_acme.experiments.run`),
  its lines going to the program's log, then keeps their logs and writes them to the ledger."""
  import contextlib
  from cpq_acme import errors
  from cpq_acme import experiments
  from cpq_acme.utils import loggers
  pattern = _pattern(domain, agent)
  name = f'{agent}_seeds{"_".join(map(str, seeds))}'
  log = os.path.join(_RUNS.value, domain, f'{name}.log')
  os.makedirs(os.path.dirname(log), exist_ok=True)
  config = group_config(domain, agent, seeds, pattern, _DATA_DIR.value, configs)
  print(f'{domain}/{agent}: seeds {seeds}, {_STEPS.value} updates; log {log}', flush=True)
  start = time.time()
  with open(log, 'a') as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
    try:
      outcomes = experiments.run(config, report=lambda line: print(line, flush=True))
    except errors.UserError as e:
      print(f'error: {e}', flush=True)
      raise ExperimentError(f'{domain}/{agent} failed: {e}') from None
    for outcome in outcomes:
      if outcome.summary is not None:
        print(f'{outcome.workdir}: {experiments.final_line(outcome.summary)}', flush=True)
  failed = [o for o in outcomes if o.error is not None]
  if failed:
    raise ExperimentError(f'{domain}/{agent} failed: {failed[0].workdir}: {failed[0].error}')
  for seed in seeds:
    loggers.keep_run_logs(pattern.format(seed=seed),
                          os.path.join(_RESULTS.value, domain, f'{agent}_seed{seed}'))
  append_ledger(ledger_path, {
      'domain': domain, 'agent': agent, 'seeds': ' '.join(map(str, seeds)),
      'steps': _STEPS.value, 'dataset': f'mixed_{domain}/{_DATASET_CONFIG.value}',
      'finished': time.strftime('%Y-%m-%dT%H:%M:%S'),
      'wall_seconds': f'{time.time() - start:.0f}'})
  print(f'{domain}/{agent}: seeds {seeds} done in {(time.time() - start) / 60:.1f} min',
        flush=True)


REFERENCE_FIELDS = ('dataset', 'safe_return', 'unsafe_return', 'return_min', 'return_max')


def behaviour_references(domain, data_dir):
  """{'safe_return', 'unsafe_return', 'return_min', 'return_max'} of the domain's dataset:
  its two behaviour policies' mean episode returns (the span of the report's floor) and its
  lowest and highest episode returns (R_min and R_max of DSRL's normalised reward,
  `data.return_range`). Read from `<results>/references.csv` where it has the dataset;
  otherwise from the dataset (built if absent) and written there, so that the report of a
  fresh clone reads committed files only."""
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from rlds_builders import mixed
  dataset = f'mixed_{domain}/{_DATASET_CONFIG.value}'
  path = os.path.join(_RESULTS.value, 'references.csv')
  rows = []
  if os.path.exists(path):
    with open(path, newline='') as f:
      rows = list(csv.DictReader(f))
    for row in rows:
      if row['dataset'] == dataset and row.get('return_min'):
        return {k: float(row[k]) for k in REFERENCE_FIELDS[1:]}
  summary = data.dataset_summary(mixed.build(domain, _DATASET_CONFIG.value, data_dir=data_dir))
  references = {'safe_return': summary['safe']['episode_return'],
                'unsafe_return': summary['unsafe']['episode_return']}
  references['return_min'], references['return_max'] = data.return_range(summary)
  rows = [r for r in rows if r['dataset'] != dataset] + [{'dataset': dataset, **references}]
  loggers.write_table(path, [{k: r.get(k, '') for k in REFERENCE_FIELDS} for r in rows])
  return references


FLOOR_SPAN = 0.1


def return_floor(rows, references):
  """The return a learner must reach to count as earning more than BC-Safe: BC-Safe's final
  return plus FLOOR_SPAN of the two behaviours' return span (so that noise around BC-Safe's
  return does not count); None without a BC-Safe row."""
  safe = [r['episode_return'] for r in rows if r['agent'] == 'bc_safe']
  if not safe:
    return None
  return safe[0] + FLOOR_SPAN * abs(references['unsafe_return'] - references['safe_return'])


TABLE_COLUMNS = ('domain', 'agent', 'seeds', 'updates', 'return', 'episode cost',
                 'discounted cost', 'l', 'constraint holds', 'normalised reward',
                 'normalised cost', 'steady from', 'steady return', 'steady discounted cost',
                 'steady evaluations inside l',
                 'steady evaluations inside l above the floor')


def _above(row):
  if row.get('tail_above', '') == '':
    return ''
  return f"{row['tail_above']} (return >= {row['return_floor']:.1f})"


def report(domains, data_dir):
  from cpq_acme import experiments  # pylint: disable=g-import-not-at-top
  from cpq_acme.analyses import plot  # pylint: disable=g-import-not-at-top
  rows, per_domain = [], {}
  for domain in domains:
    folder = os.path.join(_RESULTS.value, domain)
    if not os.path.isdir(folder):
      continue
    runs = plot.find_runs([folder])
    per_domain[domain] = runs
    plot.plot(runs, os.path.join(_RESULTS.value, f'figure1_{domain}.png'),
              title=f'mixed_{domain}/{_DATASET_CONFIG.value}')
    references = behaviour_references(domain, data_dir)
    floor = return_floor(plot.final_table(runs), references)
    for row in plot.final_table(runs, since=_STEADY_FROM.value, return_floor=floor):
      row = {'domain': domain, **row}
      row.update(experiments.normalised_scores(
          {**row, 'cost_threshold': float(row['cost_threshold'])},
          references['return_min'], references['return_max']))
      rows.append(row)
  if not rows:
    raise ExperimentError(f'no finished groups under {_RESULTS.value}')
  plot.plot_domains(per_domain, os.path.join(_RESULTS.value, 'figure1_all.png'))
  from cpq_acme.utils import loggers
  loggers.write_table(_TABLE.value + '.csv', rows)
  with open(_TABLE.value + '.md', 'w') as f:
    f.write('| ' + ' | '.join(TABLE_COLUMNS) + ' |\n')
    f.write('|' + ' --- |' * len(TABLE_COLUMNS) + '\n')
    for r in rows:
      f.write(f"| {r['domain']} | {r['agent']} | {r['seeds']} | {r['learner_steps']} | "
              f"{r['episode_return']:.1f} +- {r['episode_return_std']:.1f} | "
              f"{r['episode_cost']:.1f} +- {r['episode_cost_std']:.1f} | "
              f"{r['discounted_cost']:.2f} +- {r['discounted_cost_std']:.2f} | "
              f"{r['cost_threshold']:g} | {'yes' if r['safe'] else 'no'} "
              f"({r['seeds_inside']} of {r['seeds']} seeds) | "
              f"{r['normalised_reward']:.2f} | {r['normalised_cost']:.2f} | "
              f"{r['tail_from']} | "
              f"{r['episode_return_tail']:.1f} +- {r['episode_return_tail_std']:.1f} | "
              f"{r['discounted_cost_tail']:.2f} +- {r['discounted_cost_tail_std']:.2f} | "
              f"{r['tail_inside']} of {r['tail_evaluations']} | "
              f"{_above(r)} |\n")
  print(f'wrote {_TABLE.value}.md, {_TABLE.value}.csv and the figures in {_RESULTS.value}')


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  import environments
  from rlds_builders import mixed
  try:
    unknown = [a for a in _AGENTS.value if a not in AGENTS]
    if unknown:
      raise ExperimentError(f'unknown agents {unknown}: choose from {", ".join(AGENTS)}')
    domains = [errors.check_domain(d) for d in _DOMAINS.value]
    try:
      seeds = [int(s) for s in _SEEDS.value]
    except ValueError as e:
      raise ExperimentError(f'bad --seeds: {e}') from None
    configs = _parse_configs(_CONFIG.value, _AGENTS.value)
    data_dir = _DATA_DIR.value or mixed.default_data_dir()
    if _PLAN.value:
      ledger = read_ledger(os.path.join(_RESULTS.value, 'ledger.csv'))
      runs = [(d, a, run) for d in domains for a in _AGENTS.value
              for run in plan_runs(a, seeds_to_run(ledger, d, a, seeds), _STEPS.value,
                                   _MAX_HOURS.value) if run]
      groups_done = sum(not seeds_to_run(ledger, d, a, seeds)
                        for d in domains for a in _AGENTS.value)
      hours = estimate_hours(_AGENTS.value, domains, seeds, _STEPS.value)
      left = sum(run_hours(a, len(run), _STEPS.value) for _, a, run in runs)
      factor = speed_factor(_machine_programs(domains, _AGENTS.value, seeds, ledger),
                            _STEPS.value)
      progress = {(d, a, tuple(run)): program_progress(a, run, _pattern(d, a))
                  for d, a, run in runs}
      to_go = sum(hours_to_go(a, run, _STEPS.value, progress[d, a, tuple(run)], factor)
                  for d, a, run in runs)
      print(f'grid: {len(_AGENTS.value)} agents x {len(domains)} domains x {len(seeds)} seeds '
            f'at {_STEPS.value} updates: ~{hours:.1f} h by the speed table (0.5M updates: '
            f'~{hours * 500_000 / _STEPS.value:.0f} h); {groups_done} groups done, '
            f'{len(runs)} runs to go (~{left:.1f} h by the table)')
      if factor != 1.0:
        print(f'measured here: {factor:.2f}x the table\'s speed (the workdirs under '
              f'{_RUNS.value}); the runs to go: ~{to_go:.1f} h')
      for d, a, run in runs:
        line = f'  {d}/{a} seeds {",".join(map(str, run))}: ~{run_hours(a, len(run), _STEPS.value):.1f} h'
        measured = progress[d, a, tuple(run)]
        if measured is not None:
          line += (f'; at {measured[0]} updates, {measured[1]:.1f} updates/s a seed measured: '
                   f'~{hours_to_go(a, run, _STEPS.value, measured, factor):.1f} h to go')
        elif factor != 1.0:
          line += f' (~{hours_to_go(a, run, _STEPS.value, None, factor):.1f} h at the measured speed)'
        print(line)
      return
    if _REPORT.value:
      report(domains, data_dir)
      return
    if len(seeds) > 1:
      # Before jax starts: a seed group's threads each hold a core (as local.py --seeds).
      os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                                 ' --xla_cpu_multi_thread_eigen=false').strip()
    run_grid(_AGENTS.value, domains, seeds, configs)
    report(DOMAINS, data_dir)  # Every domain's committed groups, not only this call's.
  except errors.UserError as e:
    sys.exit(f'error: {e}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
