"""Does a run's cost critic know what its policy costs? Replays one of its evaluations and
compares Q_c with the costs that followed, where the policy goes and over the data.

    python launch/analyses/critic_calibration.py --workdir runs/experiment/hopper/bcq_lag_seed0
    python launch/analyses/critic_calibration.py --workdir ... \
        --output results/critic_calibration.csv

For a run of an agent with a cost critic (CPQ, BCQ-L, BEAR-L) it restores the newest
checkpoint and reruns the evaluation logged at that learner step (the same environment
seeds and policy key, so its discounted cost reproduces the evaluation.csv row, checked
and printed), recording every step. Then, with the critic's members' max (the pessimistic
estimate; the agents' own mixes of the members lie between the min and the max, also
printed):

* at the start states: Q_c(s_0, a_0) against the episode's discounted cost, the figure
  the constraint J_c(pi) <= l is judged by;
* at the policy's own states (those far enough from the episode's end that the cut-off
  sum misses < 1% of a constant cost stream): Q_c(s_t, a_t) against the discounted cost
  that followed, with their correlation;
* at the data's states, per behaviour policy: Q_c(s, pi(s)), which is what the
  Lagrangian agents' multipliers constrain on average (E_{s ~ D}[Q_c(s, pi(s))] <= l;
  BCQ-L and BEAR-L read it at the batch's states with their own mix of the members);
  and Q_c of the data's own actions beside their discounted cost-to-go in the data.
  The two differ by design where pi does not go on as the behaviour did (Q_c is the
  cost of the data's action followed by pi, the cost-to-go that of the behaviour), so
  this pair says how far the policy's continuation is from each behaviour's.

A run whose evaluated cost exceeds l while its critic's data average sits at l is told
apart this way: a critic that under-estimates the policy's own cost (extrapolation
error: the first two lines disagree), or a right critic whose average over the data's
states is not the start-state value (the first two lines agree, and the data's states,
half of them the other behaviour's, are not the states the policy visits from s_0).

CBPL (`--output results/iterate_calibration.csv`, one row per iterate) has no critic of
its evaluation policy, a mixture that draws one iterate per episode; what moves its
multiplier is each iterate's FQE cost value C_k, a data-state average as above. So it
replays the logged evaluation of the mixture (reproduced and printed, with the member
each episode drew), then evaluates every iterate alone on the same seeds and key (a
one-hot mixture: an episode that drew iterate k is replayed, which is printed too) and
sets its discounted cost from the start states beside C_k; and reads the last iterate's
FQE network, fitted to that iterate, as the cost critic above, along its own episodes
and at the data's states (where its average is C_K). The library:
`cpq_acme.analyses.critic_calibration`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import common
from cpq_acme.analyses import critic_calibration

_WORKDIR = flags.DEFINE_string('workdir', None, 'A run directory (run.json, checkpoints/, '
                               'evaluation.csv) of ' + ', '.join(critic_calibration.agents()[:-1])
                               + ' or ' + critic_calibration.agents()[-1] + '.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, "Data states sampled from each behaviour "
                               "policy's episodes.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the figures to (one row; '
                              "CBPL's: one per iterate, a table of its own).")


def main(argv):
  del argv
  common.run_command_line(lambda: critic_calibration.calibrate(
      _WORKDIR.value, _DATA_DIR.value, _STATES.value, _OUTPUT.value))


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
