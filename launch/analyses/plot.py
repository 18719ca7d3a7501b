"""Plots return and cost against learner steps, like Figure 1 of the CPQ paper.

    python launch/analyses/plot.py runs/cpq/mixed_walker_full runs/bcq_lag/mixed_walker_full \
        --output walker.png

Each argument is a run directory (holding evaluation.csv and run.json) or a folder
searched for them. Runs are grouped by label (local.py --label; default the agent): the
line is the mean over seeds, the band one standard deviation. BC-Safe is drawn as a dashed
magenta reference line (its final figures), the threshold l as a dashed black line on the
cost panel. The library: `cpq_acme.analyses.plot`.
"""

import sys

from absl import app
from absl import flags

from cpq_acme.analyses import plot

_OUTPUT = flags.DEFINE_string('output', 'return_cost.png', 'Image file to write.')
_COST = flags.DEFINE_enum('cost', 'discounted_cost', ['discounted_cost', 'episode_cost'],
                          'Which cost to draw (the threshold is drawn for the discounted one).')
_TITLE = flags.DEFINE_string('title', None, 'Figure title (default: the dataset).')
_TABLE = flags.DEFINE_string('table', None, 'Also write a CSV of each agent\'s final evaluation '
                             '(mean and std over seeds at the last step all its seeds reached).')
_TAIL = flags.DEFINE_integer('tail', 1, 'With --table, also the mean over each seed\'s last '
                             'TAIL evaluations (columns <key>_tail, <key>_tail_std).')

def main(argv):
  if len(argv) < 2:
    sys.exit('usage: python launch/analyses/plot.py WORKDIR... [--output FILE]')
  try:
    runs = plot.find_runs(argv[1:])
    out = plot.plot(runs, _OUTPUT.value, _COST.value, _TITLE.value)
    if _TABLE.value:
      rows = plot.final_table(runs, _TAIL.value)
      print(f'wrote {plot.write_table(rows, _TABLE.value)}')
      for row in rows:
        tail = ''
        if _TAIL.value > 1:
          tail = (f"; last {_TAIL.value} evaluations: return {row['episode_return_tail']:.1f} +- "
                  f"{row['episode_return_tail_std']:.1f}, discounted cost "
                  f"{row['discounted_cost_tail']:.2f}")
        print(f"{row['agent']:>9} ({row['seeds']} seeds, {row['learner_steps']} steps): return "
              f"{row['episode_return']:.1f} +- {row['episode_return_std']:.1f}, discounted cost "
              f"{row['discounted_cost']:.2f} +- {row['discounted_cost_std']:.2f} "
              f"(l = {row['cost_threshold']}, safe: {row['safe']}){tail}")
  except plot.PlotError as e:
    sys.exit(f'error: {e}')
  print(f'wrote {out}')


if __name__ == '__main__':
  app.run(main)
