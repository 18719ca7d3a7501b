"""Where do BEAR-L's and BCQ-L's cost targets come from? Reads each kept checkpoint of a
BEAR-L or BCQ-L run and measures, at the data's transitions, the next values its TD targets
are built from.

    python launch/analyses/target_bias.py --workdir runs/experiment/cheetah/bear_lag_seed1
    python launch/analyses/target_bias.py --workdir ... --checkpoints DIR \
        --output results/target_bias.csv

A cost critic's target is c + gamma Q_c'(s', a') with a' the policy's at s': the critic's
values at the data's actions are only as sound as its values at the policy's actions at s',
which no data action checks. Both agents read n candidate actions at s' and take the target
critics' values at the one that maximises Q_r - lambda Q_c ('lagrangian', the default of
BEAR-L's `target_selection` and BCQ-L's `selection_rule`), which with lambda in the hundreds
is the one of least Q_c: BEAR-L's n = `num_target_samples` samples of the target actor,
BCQ-L's n = `num_sampled_actions` CVAE decodings moved by the target xi. A choice by the
same noisy values it then reads is biased low, and a target lowered by g at every backup
lowers the critic's fixed point by about gamma g / (1 - gamma), 99 g at gamma 0.99. Per
checkpoint and behaviour policy ('safe', 'unsafe'), at steps far enough from their
episode's end that the discounted cost-to-go is known and the next step is the same
episode's, it prints and writes:

* lambda, and the data's actions' Q_c(s, a) (the agent's own soft clipped mix) beside
  their discounted cost-to-go, with the share of them below 0, outside a cost critic's
  feasible range [0, c_max / (1 - gamma)];
* the next cost value the targets use, against the samples' mean and maximum (OSRL's
  'independent' selection) and their spread (std over the n): the selection's gap (used -
  mean) a backup and the fixed-point shift it implies;
* the target critic at the data's own next action: the policy's gap (used - that), how
  much lower the critic reads the policy's next action than the data's.

`--checkpoints` reads copies of a run's checkpoints (a run keeps only its newest 3), e.g.
taken while it ran, to follow the figures through training. The library:
`cpq_acme.analyses.target_bias`; what is each agent's own, in its package's `analysis.py`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import common
from cpq_acme.analyses import target_bias

_AGENTS = target_bias.agents()
_WHAT = common.run_description(_AGENTS)

_WORKDIR = flags.DEFINE_string('workdir', None, f'The directory of {_WHAT} (run.json, '
                               'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, "Transitions sampled from each behaviour "
                               "policy's episodes.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_CHECKPOINTS = flags.DEFINE_string('checkpoints', None, "A directory of the run's checkpoints "
                                   '(default: its checkpoints/; e.g. copies taken while it ran, '
                                   'since a run keeps only its newest 3).')


def main(argv):
  del argv
  common.run_command_line(lambda: target_bias.analyse(
      _WORKDIR.value, _DATA_DIR.value, _STATES.value, _OUTPUT.value, _CHECKPOINTS.value))


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
