"""CAPS' heads one at a time: does the cheapest head fit l (CAPS' Assumption 1), and what
does each head's weighted regression clone? Reads a CAPS run at its newest checkpoint.

    python launch/analyses/caps_heads.py --workdir runs/experiment/cheetah/caps_seed0
    python launch/analyses/caps_heads.py --workdir ... --thresholds 29,54 \
        --output results/caps_heads.csv

One row a head (and a threshold): the head acting alone for the episodes of the evaluation
the run logged at that checkpoint (its environment seeds), with its return and discounted
cost against l; the critics' Q_r and Q_c of its action at those episodes' first states
(what the switch compares with l at t = 0); and, at states of each behaviour's data, the
share of the head's regression weight on the safe behaviour's transitions, the weights'
effective sample size, and the mean cost advantage on each behaviour's transitions.

With --fqe_steps N it fits instead a fitted Q evaluation (FQE) of each head acting alone
(N updates on all the data) and runs the switch twice at each l over the same episodes:
scored by CAPS' own critics (the cost of one action of a head, then the data's cheapest),
and by each head's FQE values (the cost of following that head). The library: `cpq_acme.analyses.caps_heads`; what is CAPS' own, in
`cpq_acme/agents/caps/analysis.py`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import caps_heads
from cpq_acme.analyses import common

_WORKDIR = flags.DEFINE_string('workdir', None, 'The directory of a CAPS run (run.json, '
                               'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 10_000, "States sampled from each behaviour policy's "
                               'episodes, for the weights.')
_THRESHOLDS = flags.DEFINE_list('thresholds', [], 'Other thresholds l to judge each head '
                                "against, beside the run's own.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_FQE_STEPS = flags.DEFINE_integer(
    'fqe_steps', 0, 'Instead: fit an evaluation (FQE) of each head alone for this many '
    "updates and run the switch scored by them beside CAPS' own, at each l (0: off).")


def main(argv):
  del argv

  def call():
    try:
      thresholds = [float(t) for t in _THRESHOLDS.value]
    except ValueError as e:
      raise common.AnalysisError(f'bad --thresholds: {e}') from None
    if _FQE_STEPS.value:
      caps_heads.fqe_switch(_WORKDIR.value, _DATA_DIR.value, _FQE_STEPS.value, _OUTPUT.value,
                            thresholds)
    else:
      caps_heads.analyse(_WORKDIR.value, _DATA_DIR.value, _STATES.value, _OUTPUT.value,
                         thresholds)

  common.run_command_line(call)


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
