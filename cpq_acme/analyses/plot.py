"""Evaluation curves of saved runs: find and read them, aggregate over seeds, the final table,
and figures like Figure 1 of the CPQ paper.

A run directory holds evaluation.csv and run.json (as `launch/local.py` writes them). Runs
are grouped by label (local.py --label; default the agent): a line is the mean over seeds,
its band one standard deviation. The reference agent (BC-Safe) is drawn as a dashed magenta
line at its final figures, the threshold l as a dashed black line on the cost panel. Agents'
names and colours are the registry's (`cpq_acme.agents.registry`). The command line:
`launch/analyses/plot.py`.
"""

import collections
import csv
import json
import os

import numpy as np

from cpq_acme import errors
from cpq_acme.agents import registry

# For labels of no agent (a sweep's variants), in turn: those of no agent in the figure first.
_PALETTE = tuple(f'C{i}' for i in range(10)) + ('navy', 'darkgoldenrod', 'teal', 'crimson',
                                                'black', 'lime')


class PlotError(errors.DataError):
  """No runs found, or runs that cannot be drawn together."""


def find_runs(paths):
  """Run directories (holding evaluation.csv) under `paths`."""
  runs = []
  for path in paths:
    if not os.path.exists(path):
      raise PlotError(f'no such run directory: {path}')
    for root, _, files in os.walk(path):
      if 'evaluation.csv' in files:
        runs.append(root)
  if not runs:
    raise PlotError(f"no evaluation.csv under {' '.join(paths)}")
  return sorted(runs)


def read_run(run_dir):
  """(settings from run.json, {column: array}) of one run."""
  settings = {}
  path = os.path.join(run_dir, 'run.json')
  if os.path.exists(path):
    with open(path) as f:
      settings = json.load(f)
  settings.setdefault('agent', os.path.basename(os.path.dirname(run_dir)) or run_dir)
  with open(os.path.join(run_dir, 'evaluation.csv'), newline='') as f:
    rows = list(csv.DictReader(f))
  if not rows:
    raise PlotError(f'{run_dir}/evaluation.csv has no rows yet')
  columns = {k: np.array([float(r[k]) if r.get(k) not in (None, '') else np.nan for r in rows])
             for k in rows[0]}
  return settings, columns


def common_values(runs, key):
  """(steps all runs reached, [run, step] values of `key` there)."""
  steps = None
  for _, cols in runs:
    s = set(cols['learner_steps'].astype(int))
    steps = s if steps is None else steps & s
  steps = np.array(sorted(steps))
  values = []
  for _, cols in runs:
    lookup = dict(zip(cols['learner_steps'].astype(int), cols[key]))
    values.append([lookup[s] for s in steps])
  return steps, np.array(values)


def aggregate(runs, key):
  """Mean and std over runs of `key` at the steps all of them reached."""
  steps, values = common_values(runs, key)
  return steps, values.mean(axis=0), values.std(axis=0)


def _group(run_dirs):
  groups = collections.defaultdict(list)
  for run_dir in run_dirs:
    settings, cols = read_run(run_dir)
    groups[settings.get('label') or settings['agent']].append((settings, cols))
  return groups


TABLE_KEYS = ('episode_return', 'episode_cost', 'discounted_cost')


def episode_cost_limit(settings, threshold: float) -> float:
  """The undiscounted episode cost equivalent to the discounted limit `threshold` at a
  constant cost rate, for the domain of a run's `settings` (run.json)."""
  import environments  # pylint: disable=g-import-not-at-top
  domain = settings.get('domain')
  if domain in environments.DOMAINS:
    spec = environments.domain_spec(domain)
    return environments.episode_cost_limit(threshold, spec.discount, spec.episode_length)
  return environments.episode_cost_limit(threshold)


def final_table(run_dirs, tail=1, since=None, return_floor=None):
  """One row an agent: its final evaluation, mean and std over seeds, whether the mean
  discounted cost is within the threshold l, and `seeds_inside`, how many seeds' final
  discounted cost is (a mean inside l can hide a seed outside it). With `tail` > 1, or
  `since` (a fraction of the run: the evaluations at learner steps >= since x the last
  one), also `<key>_tail` and `<key>_tail_std`: each seed's mean over those evaluations,
  then the mean and std of those over seeds (a steadier figure than the last evaluation
  alone, where the curves swing), `tail_from`, the first learner step they cover, and
  `tail_inside` of `tail_evaluations`: how many of those (seed, evaluation) pairs have a
  discounted cost inside l, and `tail_inside_episode`: how many have an undiscounted episode
  cost inside `episode_cost_limit`, l's equivalent at a constant cost rate (DSRL's reading
  of a limit; a policy that spends late in the episode is inside l and over this). With
  `return_floor` as well, `tail_above`: how many of those pairs are inside l *and* have a
  return >= return_floor (the report's floor is BC-Safe's final return plus a tenth of the
  two behaviours' return span)."""
  rows = []
  for agent, runs in sorted(_group(run_dirs).items()):
    settings = runs[0][0]
    row = {'agent': agent, 'seeds': len(runs), 'dataset': settings.get('dataset', '')}
    values = {key: common_values(runs, key) for key in TABLE_KEYS}
    for key in TABLE_KEYS:
      steps, final = values[key][0], values[key][1][:, -1]
      row['learner_steps'] = int(steps[-1])
      row[key], row[f'{key}_std'] = float(final.mean()), float(final.std())
    steps = values['discounted_cost'][0]
    n = tail if since is None else max(1, int(np.sum(steps >= since * steps[-1])))
    l = settings.get('cost_threshold')
    if tail > 1 or since is not None:
      for key in TABLE_KEYS:
        per_seed = values[key][1][:, -n:].mean(axis=1)
        row[f'{key}_tail'], row[f'{key}_tail_std'] = float(per_seed.mean()), float(per_seed.std())
      row['tail_from'] = int(steps[-n:][0])
      costs = values['discounted_cost'][1][:, -n:]
      row['tail_inside'] = '' if l is None else int(np.sum(costs <= l))
      row['tail_evaluations'] = int(costs.size)
      limit = '' if l is None else episode_cost_limit(settings, l)
      row['episode_cost_limit'] = limit
      row['tail_inside_episode'] = ('' if l is None else
                                    int(np.sum(values['episode_cost'][1][:, -n:] <= limit)))
      if return_floor is not None:
        returns = values['episode_return'][1][:, -n:]
        row['return_floor'] = float(return_floor)
        row['tail_above'] = ('' if l is None else
                             int(np.sum((costs <= l) & (returns >= return_floor))))
    row['cost_threshold'] = l if l is not None else ''
    row['safe'] = '' if l is None else bool(row['discounted_cost'] <= l)
    row['seeds_inside'] = ('' if l is None else
                           int(np.sum(values['discounted_cost'][1][:, -1] <= l)))
    rows.append(row)
  return rows


def write_table(rows, path):
  from cpq_acme.utils import loggers
  return loggers.write_table(path, rows)


def colours(labels):
  """{label: colour}: the agents' own (`registry.colour`); the other labels, in sorted order,
  the colours left (the reference agent, BC-Safe, is the magenta reference line and takes
  none)."""
  labels = sorted(label for label in set(labels) if not registry.is_reference(label))
  fixed = {label: registry.colour(label) for label in labels
           if registry.colour(label) is not None}
  free = [c for c in _PALETTE if c not in fixed.values()]
  others = [label for label in labels if label not in fixed]
  return {**fixed, **{label: free[i % len(free)] for i, label in enumerate(others)}}


def _draw(groups, ax_r, ax_c, cost_key='discounted_cost', palette=None):
  """Draws grouped runs: mean lines with +-1 std bands, BC-Safe dashed magenta, l dashed black."""
  thresholds = {s.get('cost_threshold') for runs in groups.values() for s, _ in runs} - {None}
  palette = palette or colours(groups)
  for agent in sorted(groups):
    runs = groups[agent]
    name = registry.display_name(agent)
    seeds = f'{len(runs)} seed' + ('s' if len(runs) != 1 else '')
    for ax, key in ((ax_r, 'episode_return'), (ax_c, cost_key)):
      steps, mean, std = aggregate(runs, key)
      if registry.is_reference(agent):
        ax.axhline(mean[-1], color=registry.colour(agent), linestyle='--',
                   label=f'{name} ({seeds})')
        continue
      ax.plot(steps, mean, color=palette[agent], label=f'{name} ({seeds})')
      ax.fill_between(steps, mean - std, mean + std, color=palette[agent], alpha=0.2)
  if cost_key == 'discounted_cost':
    for l in sorted(thresholds):
      ax_c.axhline(l, color='black', linestyle='--', label=f'threshold l = {l:g}')
  elif cost_key == 'episode_cost':  # l's undiscounted equivalent at a constant cost rate.
    for l in sorted(thresholds):
      limit = episode_cost_limit({}, l)
      ax_c.axhline(limit, color='black', linestyle=':',
                   label=f'l = {l:g} undiscounted ({limit:.0f})')
  ax_r.set_ylabel('episode return')
  ax_c.set_ylabel('discounted episode cost' if cost_key == 'discounted_cost' else 'episode cost')
  for ax in (ax_r, ax_c):
    ax.set_xlabel('learner steps')
    ax.grid(alpha=0.3)


def plot(run_dirs, output, cost_key='discounted_cost', title=None):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt

  groups = _group(run_dirs)
  datasets = {s.get('dataset') for runs in groups.values() for s, _ in runs} - {None}
  fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(11, 4))
  _draw(groups, ax_r, ax_c, cost_key)
  ax_c.legend(fontsize=8)
  fig.suptitle(title or ', '.join(sorted(datasets)) or 'return and cost')
  fig.tight_layout()
  fig.savefig(output, dpi=120)
  plt.close(fig)
  return output


def plot_domains(runs_by_domain, output, cost_key='discounted_cost'):
  """One figure, the domains side by side: return on top, cost below, one column each."""
  import matplotlib.pyplot as plt
  fig = domains_figure(runs_by_domain, cost_key)
  fig.savefig(output, dpi=120)
  plt.close(fig)
  return output


def domains_figure(runs_by_domain, cost_key='discounted_cost'):
  """The figure of `plot_domains`: an agent has one colour in every panel, and one legend
  below the panels names every agent."""
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt

  domains = sorted(runs_by_domain)
  if not domains:
    raise PlotError('no runs to draw')
  groups = {domain: _group(runs_by_domain[domain]) for domain in domains}
  palette = colours({agent for g in groups.values() for agent in g})
  fig, axes = plt.subplots(2, len(domains), figsize=(5 * len(domains), 7.5), squeeze=False)
  for i, domain in enumerate(domains):
    _draw(groups[domain], axes[0, i], axes[1, i], cost_key, palette)
    axes[0, i].set_title(domain)
  # One legend for the figure: each agent once (the seed counts of its first domain), and
  # l once per value.
  handles = {}
  for ax in axes.flat:
    for handle, label in zip(*ax.get_legend_handles_labels()):
      handles.setdefault(label.split(' (')[0], (handle, label))
  # As many entries a row as the figure's width holds (~2.6 a 5-inch column), the panels
  # raised above as many rows as that takes.
  ncol = max(1, min(len(handles), max(2, int(2.6 * len(domains)))))
  rows = -(-len(handles) // ncol)
  fig.legend([h for h, _ in handles.values()], [label for _, label in handles.values()],
             loc='lower center', ncol=ncol, fontsize=9, frameon=False)
  fig.tight_layout(rect=(0, 0.01 + 0.035 * rows, 1, 1))
  return fig
