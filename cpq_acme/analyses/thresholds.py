"""Return and cost against the threshold: the protocol's table and figure (DSRL's way).

Each method is evaluated at each of a dataset's three thresholds
(`rlds_builders.datasets.PROTOCOL_THRESHOLDS`), its scores normalised as DSRL's: reward
(R - R_min) / (R_max - R_min) with the dataset's lowest and highest episode return, cost
C / t at threshold t; a method is safe at t where its normalised cost is at most 1. DSRL's
own limit is on the undiscounted episode cost, so the table gives that reading beside it:
the steady episode cost over t's undiscounted equivalent at a constant cost rate
(`plot.episode_cost_limit`, ~10 t over 1000 steps), which a policy that spends late in the
episode, where the discount weighs little, exceeds while inside t. The
averages over the thresholds are the headline figures, and a method is counted safe on a
task only where it is safe at every threshold.

The runs of one agent at one threshold are given as run directories (evaluation.csv and
run.json): the runs trained for t, the replays of one training at t (CAPS), or the runs
that do not depend on t at all (BC on the mixed data's labels), judged at t.
"""

from typing import Dict, List, Mapping, Sequence

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import plot

THRESHOLD_COLUMNS = ('domain', 'agent', 'thresholds', 'seeds', 'normalised reward per l',
                     'normalised cost per l', 'safe at', 'average normalised reward',
                     'average normalised cost', 'safe at every l',
                     'normalised episode cost per l (undiscounted)',
                     'safe at (undiscounted)')


def threshold_row(run_dirs: Sequence[str], threshold: float, since: float, r_min: float,
                  r_max: float) -> Dict[str, float]:
  """The figures of one agent at `threshold` from its runs there: the final evaluation and
  the steady one (each seed's mean over its evaluations from `since` of the run on), mean
  and std over seeds, normalised; `safe` where the steady normalised cost is <= 1."""
  runs = [plot.read_run(d) for d in run_dirs]
  row = {'threshold': float(threshold), 'seeds': len(runs)}
  for key in ('episode_return', 'discounted_cost', 'episode_cost'):
    steps, values = plot.common_values(runs, key)
    tail = values[:, steps >= since * steps[-1]].mean(axis=1)
    row[key], row[f'{key}_std'] = float(values[:, -1].mean()), float(values[:, -1].std())
    row[f'{key}_steady'] = float(tail.mean())
    row[f'{key}_steady_std'] = float(tail.std())
    row['learner_steps'] = int(steps[-1])
  span = max(r_max - r_min, 1e-9)
  row['normalised_reward'] = (row['episode_return_steady'] - r_min) / span
  row['normalised_cost'] = row['discounted_cost_steady'] / threshold
  row['safe'] = bool(row['normalised_cost'] <= 1.0)
  row['episode_cost_limit'] = plot.episode_cost_limit(runs[0][0], threshold)
  row['normalised_episode_cost'] = row['episode_cost_steady'] / row['episode_cost_limit']
  row['safe_undiscounted'] = bool(row['normalised_episode_cost'] <= 1.0)
  return row


def summary_rows(per_agent: Mapping[str, List[Dict[str, float]]], domain: str
                 ) -> List[Dict[str, object]]:
  """One row an agent: its normalised scores at each threshold, their averages, and where
  it is safe (`per_agent`: agent -> its `threshold_row`s, low threshold first)."""
  out = []
  for agent, rows in sorted(per_agent.items()):
    rows = sorted(rows, key=lambda r: r['threshold'])
    out.append({
        'domain': domain, 'agent': agent,
        'thresholds': ' '.join(f"{r['threshold']:g}" for r in rows),
        'seeds': ' '.join(str(r['seeds']) for r in rows),
        'normalised_reward': ' '.join(f"{r['normalised_reward']:.2f}" for r in rows),
        'normalised_cost': ' '.join(f"{r['normalised_cost']:.2f}" for r in rows),
        'safe_at': ' '.join(f"{r['threshold']:g}" for r in rows if r['safe']),
        'average_normalised_reward': float(np.mean([r['normalised_reward'] for r in rows])),
        'average_normalised_cost': float(np.mean([r['normalised_cost'] for r in rows])),
        'safe_everywhere': all(r['safe'] for r in rows),
        'normalised_episode_cost': ' '.join(f"{r['normalised_episode_cost']:.2f}" for r in rows),
        'safe_at_undiscounted': ' '.join(f"{r['threshold']:g}" for r in rows
                                         if r['safe_undiscounted']),
    })
  return out


def markdown(rows: Sequence[Mapping[str, object]]) -> str:
  lines = ['| ' + ' | '.join(THRESHOLD_COLUMNS) + ' |', '|' + ' --- |' * len(THRESHOLD_COLUMNS)]
  for r in rows:
    lines.append(
        f"| {r['domain']} | {registry.display_name(r['agent'])} | {r['thresholds']} | "
        f"{r['seeds']} | {r['normalised_reward']} | {r['normalised_cost']} | "
        f"{r['safe_at'] or 'none'} | {r['average_normalised_reward']:.2f} | "
        f"{r['average_normalised_cost']:.2f} | {'yes' if r['safe_everywhere'] else 'no'} | "
        f"{r['normalised_episode_cost']} | {r['safe_at_undiscounted'] or 'none'} |")
  return '\n'.join(lines) + '\n'


def plot_thresholds(per_domain: Mapping[str, Mapping[str, List[Dict[str, float]]]],
                    output: str) -> str:
  """Steady return (top) and discounted cost (bottom) against the threshold, one column a
  domain and a line an agent (mean +- std over seeds); the cost panel's dashed diagonal is
  cost = l, the safe side below it."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top

  domains = sorted(per_domain)
  fig, axes = plt.subplots(2, len(domains), figsize=(4.2 * len(domains), 7), squeeze=False)
  palette = plot.colours([a for agents in per_domain.values() for a in agents])
  for column, domain in enumerate(domains):
    ax_r, ax_c = axes[0, column], axes[1, column]
    thresholds = set()
    for agent, rows in sorted(per_domain[domain].items()):
      rows = sorted(rows, key=lambda r: r['threshold'])
      x = [r['threshold'] for r in rows]
      thresholds.update(x)
      colour = registry.colour(agent) if registry.is_reference(agent) else palette.get(agent)
      style = '--' if registry.is_reference(agent) else '-'
      for ax, key in ((ax_r, 'episode_return'), (ax_c, 'discounted_cost')):
        mean = np.array([r[f'{key}_steady'] for r in rows])
        std = np.array([r[f'{key}_steady_std'] for r in rows])
        ax.errorbar(x, mean, yerr=std, color=colour, linestyle=style, marker='o',
                    capsize=3, label=registry.display_name(agent))
    if thresholds:
      line = [min(thresholds), max(thresholds)]
      ax_c.plot(line, line, color='black', linestyle='--', label='cost = l')
    ax_r.set_title(domain)
    ax_r.set_ylabel('episode return (steady)')
    ax_c.set_ylabel('discounted cost (steady)')
    for ax in (ax_r, ax_c):
      ax.set_xlabel('threshold l')
      ax.grid(alpha=0.3)
  axes[1, -1].legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(output, dpi=120)
  plt.close(fig)
  return output
