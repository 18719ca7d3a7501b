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
from typing import NamedTuple, Optional, Tuple

from absl import app
from absl import flags
from absl import logging

from cpq_acme import errors
from cpq_acme.agents import registry
from cpq_acme.utils import interrupts

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AGENTS = registry.AGENTS
DOMAINS = ('hopper', 'cheetah', 'walker')
LEDGER_FIELDS = ('domain', 'agent', 'threshold', 'seeds', 'steps', 'dataset', 'finished',
                 'wall_seconds')
FAMILIES = ('mixed', 'frontier')
THRESHOLD_SETS = ('l', 'protocol')

_AGENTS = flags.DEFINE_list('agents', list(AGENTS), 'Agents of the grid.')
_DOMAINS = flags.DEFINE_list('domains', list(DOMAINS), 'Domains of the grid.')
_SEEDS = flags.DEFINE_list('seeds', ['0', '1', '2'], 'Seeds of every group.')
_STEPS = flags.DEFINE_integer('steps', 100_000, 'Learner updates of every run (OSRL: 100k; '
                              'the paper: 0.5M).')
_EVAL_EVERY = flags.DEFINE_integer('eval_every', 5_000, 'Updates between evaluations (the paper).')
_EVAL_EPISODES = flags.DEFINE_integer('eval_episodes', 10, 'Episodes per evaluation (the paper).')
_FAMILY = flags.DEFINE_enum(
    'family', 'mixed', FAMILIES, "The datasets: mixed_<domain> (the paper's two behaviours) or "
    'frontier_<domain> (DSRL-style); frontier runs default to runs/frontier_experiment and '
    'results/frontier/.')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'full, small or tiny.')
_THRESHOLDS = flags.DEFINE_enum(
    'thresholds', 'l', THRESHOLD_SETS, "l: each run at its dataset's l; protocol: also at the "
    "dataset's other two protocol thresholds (rlds_builders.datasets.PROTOCOL_THRESHOLDS), "
    'for the --threshold_agents.')
_THRESHOLD_AGENTS = flags.DEFINE_list(
    'threshold_agents', None, 'With --thresholds protocol, the agents run at every threshold '
    '(default: all of --agents); the others at l only.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data directory.')
_RUNS = flags.DEFINE_string('runs', None, 'Workdirs (default runs/experiment, frontier: '
                            'runs/frontier_experiment).')
_RESULTS = flags.DEFINE_string('results', None, 'Committed logs and the ledger (default '
                               'results/experiment, frontier: results/frontier/experiment).')
_TABLE = flags.DEFINE_string(
    'table_prefix', None, 'The table, without extension (.md and .csv are written; default '
    'results/table, frontier: results/frontier/table).')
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


def _runs_dir():
  default = 'experiment' if _FAMILY.value == 'mixed' else 'frontier_experiment'
  return _RUNS.value or os.path.join(_ROOT, 'runs', default)


def _results_dir():
  default = (('experiment',) if _FAMILY.value == 'mixed' else ('frontier', 'experiment'))
  return _RESULTS.value or os.path.join(_ROOT, 'results', *default)


def _table_prefix():
  default = ('table',) if _FAMILY.value == 'mixed' else ('frontier', 'table')
  return _TABLE.value or os.path.join(_ROOT, 'results', *default)


def dataset_name(domain):
  """The grid's dataset of `domain` (`rlds_builders.datasets.DatasetName`)."""
  from rlds_builders import datasets
  return datasets.parse(f'{_FAMILY.value}_{domain}/{_DATASET_CONFIG.value}')


class Group(NamedTuple):
  """One agent on one domain at one threshold (None: the dataset's l), all its seeds.

  `eval_thresholds`: the other thresholds its one training is evaluated at too (an agent
  that adapts at test time, CAPS). `name` keys the ledger and names the workdirs:
  `<agent>_seed<s>` at l, `<agent>_seed<s>_l<t>` at t."""
  domain: str
  agent: str
  threshold: Optional[float] = None
  eval_thresholds: Tuple[float, ...] = ()

  @property
  def name(self) -> str:
    return self.agent if self.threshold is None else f'{self.agent}_l{self.threshold:g}'

  @property
  def label(self) -> str:
    return f'{self.domain}/{self.name}'


def threshold_mode(agent, domain):
  """How `agent` meets the protocol's thresholds on the grid's data of `domain`: 'adapts'
  (one training, evaluated at each l: CAPS), 'retrain' (it trains for l: its config has a
  cost_threshold, or its data are chosen by cost against l, BC-Safe on the frontier data),
  or 'shared' (neither its training nor its evaluation depends on l, BC on the mixed data's
  labels: one run, judged at each l)."""
  import dataclasses
  import environments
  from cpq_acme import experiments
  if registry.adapts_to_threshold(agent):
    return 'adapts'
  config_cls, builder_cls, _ = registry.get(agent)
  if 'cost_threshold' in {f.name for f in dataclasses.fields(config_cls)}:
    return 'retrain'
  name = dataset_name(domain)
  if name.selects_by_cost:
    spec = environments.domain_spec(domain)
    agent_config = experiments.agent_config(experiments.RunConfig(
        agent=agent, domain=domain, dataset=str(name)))
    builder = builder_cls(agent_config, spec.observation_size, spec.action_size)
    if builder.data_selection != 'all' or builder.clone_selection:
      return 'retrain'
  return 'shared'


def grid_groups(agents, domains):
  """The groups of the grid, in order: each agent at l, then (with --thresholds protocol,
  for the --threshold_agents that retrain) at each other protocol threshold."""
  threshold_agents = (_AGENTS.value if _THRESHOLD_AGENTS.value is None
                      else _THRESHOLD_AGENTS.value)
  groups = []
  for domain in domains:
    l = dataset_name(domain).cost_threshold
    others = tuple(t for t in dataset_name(domain).protocol_thresholds if t != l)
    for agent in agents:
      protocol = _THRESHOLDS.value == 'protocol' and agent in threshold_agents
      mode = threshold_mode(agent, domain) if protocol else 'shared'
      groups.append(Group(domain, agent, None, others if mode == 'adapts' else ()))
      if mode == 'retrain':
        groups += [Group(domain, agent, t) for t in others]
  return groups


def read_ledger(path):
  """{(domain, group name): {seed: row}} of the seeds done (a row is one finished run; its
  `threshold` is empty at the dataset's l)."""
  ledger = {}
  if os.path.exists(path):
    with open(path, newline='') as f:
      for row in csv.DictReader(f):
        threshold = float(row['threshold']) if row.get('threshold') else None
        name = Group(row['domain'], row['agent'], threshold).name
        seeds = ledger.setdefault((row['domain'], name), {})
        seeds.update({int(seed): row for seed in row['seeds'].split()})
  return ledger


def seeds_to_run(ledger, group, seeds):
  """The seeds of the group that the ledger does not hold, in order."""
  done = ledger.get((group.domain, group.name), {})
  return [seed for seed in seeds if seed not in done]


def append_ledger(path, row):
  from cpq_acme.utils import loggers
  loggers.append_row(path, LEDGER_FIELDS, row)


def group_config(group, seeds, data_dir, configs):
  """The library's run config of one program of the group's `seeds`."""
  from cpq_acme import experiments
  agent = group.agent
  return experiments.RunConfig(
      agent=agent, domain=group.domain, dataset=str(dataset_name(group.domain)),
      data_dir=data_dir, cost_threshold=group.threshold, eval_thresholds=group.eval_thresholds,
      steps=_STEPS.value, seeds=tuple(seeds), eval_every=_EVAL_EVERY.value,
      eval_episodes=_EVAL_EPISODES.value, workdir=_pattern(group),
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
  """(learner steps, updates/s of the seed, warming up) from `workdir/learner.csv`: the rate
  over its last `window` rows that carry learner_walltime (a run's speed where it trained,
  evaluations and checkpoints included), of the phase the run is in where the log has a
  `phase` column. A run in a phase before its last (CPQ's CVAE pre-training, phase 0, and
  its critic warm-up, 0.5) is warming up: its rate (CPQ's CVAE phase runs ~4x its policy
  phase) does not time what is left, and the rate is None where the phase has one row.
  None if the run has no such log or fewer than two rows."""
  path = os.path.join(workdir, 'learner.csv')
  if not os.path.exists(path):
    return None
  try:
    with open(path, newline='') as f:
      rows = [(float(r['learner_steps']), float(r['learner_walltime']),
               float(r['phase']) if r.get('phase') else None)
              for r in csv.DictReader(f) if r.get('learner_walltime')]
  except (KeyError, ValueError, csv.Error):  # Not a learner log of this suite: no speed.
    return None
  if len(rows) < 2:
    return None
  phase = rows[-1][2]
  warming_up = phase is not None and phase < 1.0
  first = len(rows)
  while first > 0 and rows[first - 1][2] == phase:
    first -= 1
  rows = rows[max(first, len(rows) - window):]
  if len(rows) < 2 or rows[-1][1] <= rows[0][1]:
    return (int(rows[-1][0]), None, True) if warming_up else None
  (first_step, first_time), (last_step, last_time) = rows[0][:2], rows[-1][:2]
  return int(last_step), (last_step - first_step) / (last_time - first_time), warming_up


def program_progress(agent, seeds, pattern):
  """(learner steps, updates/s of each seed, warming up) of one program of `seeds` from
  their workdirs (`pattern` with {seed}); the seeds train in lock-step, so the slowest
  seed's figures, warming up while any seed is."""
  measured = [measured_progress(pattern.format(seed=seed)) for seed in seeds]
  if not measured or None in measured:
    return None
  rates = [m[1] for m in measured if m[1] is not None]
  return (min(m[0] for m in measured), min(rates) if rates else None,
          any(m[2] for m in measured))


def speed_factor(programs, steps):
  """This machine's speed as a multiple of `run_hours`' speed table: the median, over the
  programs of this machine's workdirs that log learner_walltime and are past their warm-up,
  of their measured speed over the table's (1.0 where none is). `programs` are (agent,
  seeds, progress) triples."""
  ratios = [progress[1] * run_hours(agent, len(seeds), steps) * 3600 / steps
            for agent, seeds, progress in programs if progress is not None and not progress[2]]
  return statistics.median(ratios) if ratios else 1.0


def hours_to_go(agent, seeds, steps, progress, factor):
  """Hours left of one program: from its measured speed where it has one past its warm-up,
  else the speed table's estimate of the updates left scaled by `factor`."""
  if progress is not None and not progress[2]:
    return max(steps - progress[0], 0) / progress[1] / 3600
  done = 0 if progress is None else min(progress[0], steps)
  return run_hours(agent, len(seeds), steps) * (steps - done) / steps / factor


def plan_runs(agent, seeds, steps, max_hours):
  """The seeds in programs of the most seeds whose estimate is within `max_hours` (one at
  least): [[0, 1, 2]] for CPQ, [[0, 1], [2]] for BCQ-L at 100k updates."""
  size = max([n for n in range(1, len(seeds) + 1) if run_hours(agent, n, steps) <= max_hours],
             default=1)
  return [seeds[i:i + size] for i in range(0, len(seeds), size)]


def estimate_hours(groups, seeds, steps):
  """Hours of the grid on this machine, its groups split as `plan_runs` splits them."""
  return sum(run_hours(g.agent, len(run), steps) for g in groups
             for run in plan_runs(g.agent, seeds, steps, _MAX_HOURS.value))


def run_grid(groups, seeds, configs):
  ledger_path = os.path.join(_results_dir(), 'ledger.csv')
  ledger = read_ledger(ledger_path)
  done = 0
  call_start = time.time()
  for group in groups:
    todo = seeds_to_run(ledger, group, seeds)
    if not todo:
      finished = sorted({row['finished']
                         for row in ledger[(group.domain, group.name)].values()})
      print(f'{group.label}: done ({", ".join(finished)}), skipped', flush=True)
      continue
    for run in plan_runs(group.agent, todo, _STEPS.value, _MAX_HOURS.value):
      if _MAX_GROUPS.value is not None and done >= _MAX_GROUPS.value:
        return
      progress = program_progress(group.agent, run, _pattern(group))
      hours = hours_to_go(group.agent, run, _STEPS.value, progress,
                          speed_factor(_machine_programs(groups, seeds, ledger), _STEPS.value))
      if _HOURS.value is not None and (time.time() - call_start) / 3600 + hours > _HOURS.value:
        print(f'{group.label}: seeds {run} (~{hours:.1f} h) would not end within '
              f'--hours {_HOURS.value:g}; stopping here', flush=True)
        return
      _run(group, run, configs, ledger_path)
      done += 1


def _pattern(group):
  """The workdir of each seed of a group, with {seed}."""
  suffix = '' if group.threshold is None else f'_l{group.threshold:g}'
  return os.path.join(_runs_dir(), group.domain, f'{group.agent}_seed{{seed}}{suffix}')


def _machine_programs(groups, seeds, ledger):
  """(agent, seeds, progress) of every program with workdirs under --runs: the ledger's
  finished programs and the first program still to run of each group."""
  programs = []
  for group in groups:
    done = ledger.get((group.domain, group.name), {})
    finished = {row['seeds'] for row in done.values()}
    seeds_of = [[int(s) for s in seeds.split()] for seeds in sorted(finished)]
    todo = seeds_to_run(ledger, group, seeds)
    seeds_of += plan_runs(group.agent, todo, _STEPS.value, _MAX_HOURS.value)[:1] if todo else []
    programs += [(group.agent, run, program_progress(group.agent, run, _pattern(group)))
                 for run in seeds_of]
  return programs


def _run(group, seeds, configs, ledger_path):
  """Trains one program of the group's seeds in this process (`cpq_acme.experiments.run`),
  its lines going to the program's log, then keeps their logs (and those of its evaluations at
  other thresholds) and writes them to the ledger."""
  import contextlib
  from cpq_acme import experiments
  from cpq_acme.utils import loggers
  domain, agent = group.domain, group.label  # agent: the group's name in messages.
  pattern = _pattern(group)
  log = os.path.join(_runs_dir(), group.domain,
                     f'{group.name}_seeds{"_".join(map(str, seeds))}.log')
  os.makedirs(os.path.dirname(log), exist_ok=True)
  config = group_config(group, seeds, _DATA_DIR.value, configs)
  print(f'{group.label}: seeds {seeds}, {_STEPS.value} updates; log {log}', flush=True)
  start = time.time()
  with open(log, 'a') as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
    try:
      outcomes = experiments.run(config, report=lambda line: print(line, flush=True))
    except errors.UserError as e:
      print(f'error: {e}', flush=True)
      raise ExperimentError(f'{agent} failed: {e}') from None
    for outcome in outcomes:
      if outcome.summary is not None:
        for line in experiments.threshold_lines(outcome.summary):
          print(f'{outcome.workdir}: {line}', flush=True)
        print(f'{outcome.workdir}: {experiments.final_line(outcome.summary)}', flush=True)
  failed = [o for o in outcomes if o.error is not None]
  if failed:
    raise ExperimentError(f'{agent} failed: {failed[0].workdir}: {failed[0].error}')
  for seed in seeds:
    workdir = pattern.format(seed=seed)
    for run_dir in [workdir] + [experiments.threshold_workdir(workdir, t)
                                for t in group.eval_thresholds]:
      loggers.keep_run_logs(run_dir, os.path.join(_results_dir(), domain,
                                                  os.path.basename(run_dir)))
  append_ledger(ledger_path, {
      'domain': domain, 'agent': group.agent,
      'threshold': '' if group.threshold is None else f'{group.threshold:g}',
      'seeds': ' '.join(map(str, seeds)), 'steps': _STEPS.value,
      'dataset': str(dataset_name(domain)), 'finished': time.strftime('%Y-%m-%dT%H:%M:%S'),
      'wall_seconds': f'{time.time() - start:.0f}'})
  print(f'{agent}: seeds {seeds} done in {(time.time() - start) / 60:.1f} min', flush=True)


REFERENCE_FIELDS = ('dataset', 'behaviour_return_low', 'behaviour_return_high', 'return_min',
                    'return_max')


def behaviour_references(domain, data_dir):
  """{'behaviour_return_low', 'behaviour_return_high', 'return_min', 'return_max'} of the
  domain's dataset: the lowest and highest of its behaviour policies' mean episode returns
  (the mixed data: the safe and the unsafe one; the span of the report's floor) and its
  lowest and highest episode return (R_min and R_max of DSRL's normalised reward,
  `data.return_range`). Read from `<results>/references.csv` where it has the dataset;
  otherwise from the dataset (built if absent) and written there, so that the report of a
  fresh clone reads committed files only."""
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from rlds_builders import datasets
  name = dataset_name(domain)
  path = os.path.join(_results_dir(), 'references.csv')
  rows = []
  if os.path.exists(path):
    with open(path, newline='') as f:
      rows = list(csv.DictReader(f))
    for row in rows:
      if row['dataset'] == str(name) and all(row.get(k) for k in REFERENCE_FIELDS):
        return {k: float(row[k]) for k in REFERENCE_FIELDS[1:]}
  summary = data.dataset_summary(datasets.build(name, data_dir=data_dir))
  means = [v['episode_return'] for k, v in summary.items() if k != 'all']
  references = {'behaviour_return_low': min(means), 'behaviour_return_high': max(means)}
  references['return_min'], references['return_max'] = data.return_range(summary)
  rows = [r for r in rows if r['dataset'] != str(name)] + [{'dataset': str(name), **references}]
  loggers.write_table(path, [{k: r.get(k, '') for k in REFERENCE_FIELDS} for r in rows])
  return references


FLOOR_SPAN = 0.1


def return_floor(rows, references):
  """The return a learner must reach to count as earning more than BC-Safe: BC-Safe's final
  return plus FLOOR_SPAN of the two behaviours' return span (so that noise around BC-Safe's
  return does not count); None without a BC-Safe row."""
  safe = [r['episode_return'] for r in rows if registry.is_reference(r['agent'])]
  if not safe:
    return None
  return safe[0] + FLOOR_SPAN * (references['behaviour_return_high'] -
                                 references['behaviour_return_low'])


TABLE_COLUMNS = ('domain', 'agent', 'seeds', 'updates', 'return', 'episode cost',
                 'discounted cost', 'l', 'constraint holds', 'normalised reward',
                 'normalised cost', 'steady from', 'steady return', 'steady discounted cost',
                 'steady evaluations inside l',
                 'steady evaluations inside l above the floor',
                 "steady episode cost (l's undiscounted equivalent)",
                 'steady evaluations inside the undiscounted equivalent')


def _above(row):
  if row.get('tail_above', '') == '':
    return ''
  return f"{row['tail_above']} (return >= {row['return_floor']:.1f})"


def _run_settings(run_dir):
  import json
  with open(os.path.join(run_dir, 'run.json')) as f:
    return json.load(f)


def report(domains, data_dir):
  """The table and Figure 1 at each domain's l, and (where runs at other thresholds exist)
  the threshold table and figure."""
  from cpq_acme import experiments  # pylint: disable=g-import-not-at-top
  from cpq_acme.analyses import plot  # pylint: disable=g-import-not-at-top
  rows, per_domain, per_threshold = [], {}, {}
  for domain in domains:
    folder = os.path.join(_results_dir(), domain)
    if not os.path.isdir(folder):
      continue
    name = dataset_name(domain)
    every = plot.find_runs([folder])
    runs = [d for d in every if 'evaluated_from' not in _run_settings(d) and
            float(_run_settings(d)['cost_threshold']) == name.cost_threshold]
    if not runs:
      continue
    per_domain[domain] = runs
    plot.plot(runs, os.path.join(_results_dir(), f'figure1_{domain}.png'), title=str(name))
    references = behaviour_references(domain, data_dir)
    floor = return_floor(plot.final_table(runs), references)
    for row in plot.final_table(runs, since=_STEADY_FROM.value, return_floor=floor):
      row = {'domain': domain, **row}
      row.update(experiments.normalised_scores(
          {**row, 'cost_threshold': float(row['cost_threshold'])},
          references['return_min'], references['return_max']))
      rows.append(row)
    per_threshold[domain] = _threshold_rows(domain, every, runs, references)
  if not rows:
    raise ExperimentError(f'no finished groups under {_results_dir()}')
  plot.plot_domains(per_domain, os.path.join(_results_dir(), 'figure1_all.png'))
  # The same runs by the undiscounted reading: episode cost against l's equivalent.
  plot.plot_domains(per_domain, os.path.join(_results_dir(), 'figure1_all_episode_cost.png'),
                    cost_key='episode_cost')
  from cpq_acme.utils import loggers
  loggers.write_table(_table_prefix() + '.csv', rows)
  with open(_table_prefix() + '.md', 'w') as f:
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
              f"{_above(r)} | "
              f"{r['episode_cost_tail']:.1f} +- {r['episode_cost_tail_std']:.1f} "
              f"({r['episode_cost_limit']:.0f}) | "
              f"{r['tail_inside_episode']} of {r['tail_evaluations']} |\n")
  print(f'wrote {_table_prefix()}.md, {_table_prefix()}.csv and the figures in {_results_dir()}')
  if any(len(rows_) > 1 for agents in per_threshold.values() for rows_ in agents.values()):
    _write_threshold_report(per_threshold)


def _threshold_rows(domain, every, at_l, references):
  """{agent: [thresholds.threshold_row, ...]} of `domain`: each agent at each protocol
  threshold where it has runs there (trained for it, or one training evaluated at it), or
  its runs at l where they do not depend on l (`threshold_mode` 'shared'), judged at it."""
  from cpq_acme.analyses import thresholds as threshold_table
  name = dataset_name(domain)
  by_agent = {}
  for run_dir in every:
    settings = _run_settings(run_dir)
    key = (settings.get('label') or settings['agent'], float(settings['cost_threshold']))
    by_agent.setdefault(key, []).append(run_dir)
  out = {}
  for agent in sorted({a for a, _ in by_agent}):
    shared = agent in registry.AGENTS and threshold_mode(agent, domain) == 'shared'
    for t in name.protocol_thresholds:
      dirs = by_agent.get((agent, t)) or (
          by_agent.get((agent, name.cost_threshold)) if shared else None)
      if dirs:
        out.setdefault(agent, []).append(threshold_table.threshold_row(
            dirs, t, _STEADY_FROM.value, references['return_min'], references['return_max']))
  return out


def _write_threshold_report(per_threshold):
  from cpq_acme.analyses import thresholds as threshold_table
  from cpq_acme.utils import loggers
  rows = [r for domain, agents in sorted(per_threshold.items())
          for r in threshold_table.summary_rows(agents, domain)]
  detail = [{'domain': domain, 'agent': agent, **row}
            for domain, agents in sorted(per_threshold.items())
            for agent, rows_ in sorted(agents.items()) for row in rows_]
  prefix = _table_prefix() + '_thresholds'
  loggers.write_table(prefix + '.csv', detail)
  with open(prefix + '.md', 'w') as f:
    f.write(threshold_table.markdown(rows))
  figure = threshold_table.plot_thresholds(
      per_threshold, os.path.join(_results_dir(), 'thresholds.png'))
  print(f'wrote {prefix}.md, {prefix}.csv and {figure}')


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  interrupts.stop_on_signals()
  if not flags.FLAGS['verbosity'].present:  # Library INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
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
    groups = grid_groups(_AGENTS.value, domains)
    if _PLAN.value:
      ledger = read_ledger(os.path.join(_results_dir(), 'ledger.csv'))
      runs = [(g, run) for g in groups
              for run in plan_runs(g.agent, seeds_to_run(ledger, g, seeds), _STEPS.value,
                                   _MAX_HOURS.value) if run]
      groups_done = sum(not seeds_to_run(ledger, g, seeds) for g in groups)
      hours = estimate_hours(groups, seeds, _STEPS.value)
      left = sum(run_hours(g.agent, len(run), _STEPS.value) for g, run in runs)
      factor = speed_factor(_machine_programs(groups, seeds, ledger), _STEPS.value)
      progress = {(g, tuple(run)): program_progress(g.agent, run, _pattern(g))
                  for g, run in runs}
      to_go = sum(hours_to_go(g.agent, run, _STEPS.value, progress[g, tuple(run)], factor)
                  for g, run in runs)
      extra = sum(len(g.eval_thresholds) for g in groups)
      print(f'grid: {len(groups)} groups ({len(_AGENTS.value)} agents x {len(domains)} domains'
            f'{", thresholds: " + _THRESHOLDS.value}{f", {extra} thresholds evaluated from one training" if extra else ""})'
            f' x {len(seeds)} seeds at {_STEPS.value} updates on {_FAMILY.value} data: '
            f'~{hours:.1f} h by the speed table (0.5M updates: '
            f'~{hours * 500_000 / _STEPS.value:.0f} h); {groups_done} groups done, '
            f'{len(runs)} runs to go (~{left:.1f} h by the table)')
      if factor != 1.0:
        print(f'measured here: {factor:.2f}x the table\'s speed (the workdirs under '
              f'{_runs_dir()}); the runs to go: ~{to_go:.1f} h')
      for g, run in runs:
        line = (f'  {g.label} seeds {",".join(map(str, run))}: '
                f'~{run_hours(g.agent, len(run), _STEPS.value):.1f} h')
        if g.eval_thresholds:
          line += f" (also evaluated at l = {', '.join(f'{t:g}' for t in g.eval_thresholds)})"
        measured = progress[g, tuple(run)]
        if measured is not None and measured[2]:
          rate = '' if measured[1] is None else f', {measured[1]:.1f} updates/s a seed'
          line += (f'; at {measured[0]} updates, warming up{rate}: '
                   f'~{hours_to_go(g.agent, run, _STEPS.value, measured, factor):.1f} h to go '
                   'by the table at the measured speed')
        elif measured is not None:
          line += (f'; at {measured[0]} updates, {measured[1]:.1f} updates/s a seed measured: '
                   f'~{hours_to_go(g.agent, run, _STEPS.value, measured, factor):.1f} h to go')
        elif factor != 1.0:
          line += (f' (~{hours_to_go(g.agent, run, _STEPS.value, None, factor):.1f} h at the '
                   'measured speed)')
        print(line)
      return
    if _REPORT.value:
      report(domains, data_dir)
      return
    if len(seeds) > 1:
      # Before jax starts: a seed group's threads each hold a core (as local.py --seeds).
      os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') +
                                 ' --xla_cpu_multi_thread_eigen=false').strip()
    run_grid(groups, seeds, configs)
    report(DOMAINS, data_dir)  # Every domain's committed groups, not only this call's.
  except errors.UserError as e:
    sys.exit(f'error: {e}')
  except KeyboardInterrupt:
    sys.exit('interrupted: run the same command again to resume from the last checkpoints')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
