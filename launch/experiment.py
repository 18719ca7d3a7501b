"""The paper's experiment: agents x mixed datasets x seeds, resumable from a fresh clone.

    python launch/experiment.py --plan                 # the grid, its budget, what is done
    nohup python launch/experiment.py > runs/experiment.log 2>&1 &     # run what is left
    python launch/experiment.py --report               # figures and table from the results
    python launch/experiment.py --agents cpq,bc_safe --domains walker   # a part of the grid

A *group* is one agent on one domain with all its seeds, trained in one program
(`launch/local.py --seeds 0,1,2`, the seeds vmapped). Groups run one after another, each
in `runs/experiment/<domain>/<agent>_seed<s>` (resuming from its checkpoints if it was
stopped). When a group finishes, its logs (evaluation.csv, learner.csv, run.json of every
seed) are copied to `results/experiment/<domain>/<agent>_seed<s>/` and the group is
written to the ledger `results/experiment/ledger.csv`, with its wall time. Those are
committed, so a second call, on this machine or a fresh clone, skips every group the
ledger holds and runs the rest: a group done is never done again.

`--report` draws, from the committed logs only, one figure per domain in the style of
the paper's Figure 1 (return and discounted cost against learner steps, mean +- 1 std
over seeds; BC-Safe dashed magenta, l dashed black) and one with all domains side by
side, and writes `results/table.{md,csv}`: per agent and domain the final return,
episode cost and discounted cost (mean +- std over seeds), whether the constraint holds,
and DSRL-style normalised scores: reward (R - R_min) / (R_max - R_min) with the dataset's
two behaviour policies as R_min and R_max, cost C / l.
"""

import csv
import os
import subprocess
import sys
import time

from absl import app
from absl import flags

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AGENTS = ('cpq', 'bc_safe', 'bc_all', 'bcq_lag', 'bear_lag', 'cbpl')
DOMAINS = ('hopper', 'cheetah', 'walker')
# Updates/s of one seed alone and of three seeds grouped (summed), from
# results/benchmark_learners.md on this 2-core machine; only for --plan's estimate.
_UPDATES_PER_SECOND = {'cpq': 45.0, 'bc_safe': 600.0, 'bc_all': 600.0, 'bcq_lag': 25.0,
                       'bear_lag': 22.0, 'cbpl': 40.0}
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
_PLAN = flags.DEFINE_bool('plan', False, 'Print the grid, its estimated cost and the ledger.')
_REPORT = flags.DEFINE_bool('report', False, 'Only draw the figures and write the table.')
_MAX_GROUPS = flags.DEFINE_integer('max_groups', None, 'Stop after this many groups.')


class ExperimentError(ValueError):
  """Bad flags or results (one-line message)."""


def read_ledger(path):
  """{(domain, agent): row} of the groups done."""
  if not os.path.exists(path):
    return {}
  with open(path, newline='') as f:
    return {(r['domain'], r['agent']): r for r in csv.DictReader(f)}


def append_ledger(path, row):
  new = not os.path.exists(path)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, 'a', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=LEDGER_FIELDS)
    if new:
      writer.writeheader()
    writer.writerow({k: row[k] for k in LEDGER_FIELDS})


def group_command(domain, agent, seeds, workdir_pattern, data_dir, configs):
  command = [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--agent', agent,
             '--domain', domain, '--seeds', ','.join(map(str, seeds)),
             '--workdir', workdir_pattern, '--dataset', f'mixed_{domain}/{_DATASET_CONFIG.value}',
             '--steps', str(_STEPS.value), '--eval_every', str(_EVAL_EVERY.value),
             '--eval_episodes', str(_EVAL_EPISODES.value), '--noprogress']
  if data_dir:
    command += ['--data_dir', data_dir]
  if configs.get(agent):
    command += ['--config', configs[agent]]
  return command


def _parse_configs(items, agents):
  from cpq_acme import config_utils
  try:
    return config_utils.parse_agent_overrides(items, agents, known=AGENTS)
  except config_utils.ConfigOverrideError as e:
    raise ExperimentError(str(e)) from None


def estimate_hours(agents, domains, seeds, steps):
  """Hours of the grid on this machine (grouped seeds at ~1.3x one seed's speed)."""
  total = 0.0
  for agent in agents:
    per_group = len(seeds) * steps / (1.3 * _UPDATES_PER_SECOND[agent])
    evaluation = len(seeds) * (steps // _EVAL_EVERY.value) * _EVAL_EPISODES.value * 5.0 / 10
    total += len(domains) * (per_group + evaluation)
  return total / 3600.0


def run_grid(agents, domains, seeds, configs):
  from cpq_acme import loggers
  ledger_path = os.path.join(_RESULTS.value, 'ledger.csv')
  ledger = read_ledger(ledger_path)
  done = 0
  for domain in domains:
    for agent in agents:
      if (domain, agent) in ledger:
        print(f'{domain}/{agent}: done ({ledger[(domain, agent)]["finished"]}), skipped', flush=True)
        continue
      if _MAX_GROUPS.value is not None and done >= _MAX_GROUPS.value:
        return
      pattern = os.path.join(_RUNS.value, domain, f'{agent}_seed{{seed}}')
      log = os.path.join(_RUNS.value, domain, f'{agent}.log')
      os.makedirs(os.path.dirname(log), exist_ok=True)
      command = group_command(domain, agent, seeds, pattern, _DATA_DIR.value, configs)
      print(f'{domain}/{agent}: seeds {seeds}, {_STEPS.value} updates; log {log}', flush=True)
      start = time.time()
      with open(log, 'a') as f:
        code = subprocess.call(command, stdout=f, stderr=subprocess.STDOUT)
      if code != 0:
        with open(log) as f:
          last = (f.read().strip().splitlines() or [''])[-1]
        raise ExperimentError(f'{domain}/{agent} failed (exit {code}): {last}')
      for seed in seeds:
        loggers.keep_run_logs(pattern.format(seed=seed),
                              os.path.join(_RESULTS.value, domain, f'{agent}_seed{seed}'))
      append_ledger(ledger_path, {
          'domain': domain, 'agent': agent, 'seeds': ' '.join(map(str, seeds)),
          'steps': _STEPS.value, 'dataset': f'mixed_{domain}/{_DATASET_CONFIG.value}',
          'finished': time.strftime('%Y-%m-%dT%H:%M:%S'),
          'wall_seconds': f'{time.time() - start:.0f}'})
      done += 1
      print(f'{domain}/{agent}: done in {(time.time() - start) / 60:.1f} min', flush=True)


def normalised_scores(row, references, threshold):
  """DSRL's normalisation: reward by the two behaviour policies' mean returns, cost by l."""
  r_min, r_max = min(references), max(references)
  return {'normalised_reward': (row['episode_return'] - r_min) / max(r_max - r_min, 1e-9),
          'normalised_cost': row['discounted_cost'] / threshold}


def report(domains, data_dir):
  sys.path.insert(0, os.path.join(_ROOT, 'launch'))
  import plot  # pylint: disable=g-import-not-at-top
  from cpq_acme import data
  from rlds_builders import mixed
  rows, per_domain = [], {}
  for domain in domains:
    folder = os.path.join(_RESULTS.value, domain)
    if not os.path.isdir(folder):
      continue
    runs = plot.find_runs([folder])
    per_domain[domain] = runs
    plot.plot(runs, os.path.join(_RESULTS.value, f'figure1_{domain}.png'),
              title=f'mixed_{domain}/{_DATASET_CONFIG.value}')
    summary = data.dataset_summary(mixed.build(domain, _DATASET_CONFIG.value, data_dir=data_dir))
    references = [summary[k]['episode_return'] for k in ('safe', 'unsafe')]
    for row in plot.final_table(runs):
      row = {'domain': domain, **row}
      row.update(normalised_scores(row, references, float(row['cost_threshold'])))
      rows.append(row)
  if not rows:
    raise ExperimentError(f'no finished groups under {_RESULTS.value}')
  plot.plot_domains(per_domain, os.path.join(_RESULTS.value, 'figure1_all.png'))
  from cpq_acme import loggers
  loggers.write_table(_TABLE.value + '.csv', rows)
  with open(_TABLE.value + '.md', 'w') as f:
    f.write('| domain | agent | seeds | updates | return | episode cost | discounted cost | l | '
            'constraint holds | normalised reward | normalised cost |\n')
    f.write('| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n')
    for r in rows:
      f.write(f"| {r['domain']} | {r['agent']} | {r['seeds']} | {r['learner_steps']} | "
              f"{r['episode_return']:.1f} +- {r['episode_return_std']:.1f} | "
              f"{r['episode_cost']:.1f} +- {r['episode_cost_std']:.1f} | "
              f"{r['discounted_cost']:.2f} +- {r['discounted_cost_std']:.2f} | "
              f"{r['cost_threshold']:g} | {'yes' if r['safe'] else 'no'} | "
              f"{r['normalised_reward']:.2f} | {r['normalised_cost']:.2f} |\n")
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
    domains = [environments.check_domain(d) for d in _DOMAINS.value]
    seeds = [int(s) for s in _SEEDS.value]
    configs = _parse_configs(_CONFIG.value, _AGENTS.value)
    data_dir = _DATA_DIR.value or mixed.default_data_dir()
    if _PLAN.value:
      ledger = read_ledger(os.path.join(_RESULTS.value, 'ledger.csv'))
      todo = [(d, a) for d in domains for a in _AGENTS.value if (d, a) not in ledger]
      hours = estimate_hours(_AGENTS.value, domains, seeds, _STEPS.value)
      print(f'grid: {len(_AGENTS.value)} agents x {len(domains)} domains x {len(seeds)} seeds '
            f'at {_STEPS.value} updates: ~{hours:.1f} h on this machine (0.5M updates: '
            f'~{hours * 500_000 / _STEPS.value:.0f} h); {len(ledger)} groups done, '
            f'{len(todo)} to run: {", ".join(f"{d}/{a}" for d, a in todo) or "none"}')
      return
    if _REPORT.value:
      report(domains, data_dir)
      return
    run_grid(_AGENTS.value, domains, seeds, configs)
    report(DOMAINS, data_dir)  # Every domain's committed groups, not only this call's.
  except (ExperimentError, environments.UnknownDomainError, mixed.DatasetConfigError) as e:
    sys.exit(f'error: {e}')
  except ValueError as e:
    sys.exit(f'error: bad --seeds: {e}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
