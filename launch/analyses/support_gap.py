"""How far from the data's actions are BEAR-L's (and BCQ-L's)? Reads each kept checkpoint of
a BEAR-L or BCQ-L run and measures, at the data's states of each behaviour policy, its
evaluation's actions and its behaviour model against the data's own action there.

    python launch/analyses/support_gap.py --workdir runs/experiment/walker/bear_lag_seed0
    python launch/analyses/support_gap.py --workdir ... --checkpoints DIR \
        --output results/support_gap.csv

BEAR-L keeps its actor near the data by a penalty on the MMD between the actor's samples
and the behaviour model's (a CVAE), both pre-tanh, with a Gaussian kernel of sigma 20 by
default: MMD <= epsilon = 0.05. The evaluation acts with the best of `num_eval_samples`
actor samples by Q_r - lambda Q_c. Its actions can then miss the data's by the actor's
mean (the constraint lets the mean move), by its samples' spread (the evaluation picks a
sample far from the mean), or by the behaviour model's own error (the actor matches the
CVAE, not the data). BCQ-L acts with CVAE decodings moved by its perturbation, so its rows
hold the CVAE's and the evaluation's figures and leave the actor's empty. Per checkpoint and
behaviour policy ('safe', 'unsafe') it prints and writes (gaps are root-mean-square over
states and action dimensions, pre-tanh unless named 'action_'):

* lambda, and BEAR-L's alpha (the MMD's multiplier);
* `mean_gap`: the actor's mean against the data's action; `spread`: the actor's std a
  dimension; `eval_gap`: the evaluation's action against the data's;
* `cvae_gap`: the CVAE's mean decoding (of as many prior samples as the learner draws)
  against the data's action, how well the model the MMD matches stands in for the data;
  `cvae_spread` its decodings' std a dimension; `cvae_mode_gap` its decoding at z = 0
  against the data's action; `actor_cvae_gap` the actor's mean against that decoding;
* `mmd_cvae`, the MMD the constraint reads (the actor's samples against the CVAE's);
  `mmd_data`, the actor's samples against the data's action; `mmd_mean`, the actor's mean
  against it (a deterministic actor's MMD);
* `action_mean_gap`, `action_eval_gap`: mean |a - a_data| a dimension in the environment's
  action space, for tanh(mean) and the evaluation's action; `action_size_data`,
  `action_size_eval`: mean |a| a dimension of the data's and the evaluation's actions (the
  cost is the torque's size, and lambda Q_c pulls toward smaller torques);
* `eval_cvae_gap`: the evaluation's action against the CVAE's decoding at z = 0, and
  `action_eval_cvae_gap` the mean |a_eval - a_cvae| a dimension in actions (near +-1 a
  small move in actions is a large one pre-tanh).

A third row a checkpoint, behaviour 'policy', holds the states of the evaluation the run
logged at that step, replayed episode for episode (`replay_return` and
`replay_discounted_cost` are the replay's, equal to that evaluation.csv row's). The data
hold no action there, so the figures against the data's action are empty; the ones against
the CVAE say how far the policy strays from its behaviour model where it goes itself, where
BEAR-L's MMD was never trained and BCQ-L's perturbation is bounded all the same. The
library: `cpq_acme.analyses.support_gap`; what is each agent's own, in its package's
`analysis.py`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import common
from cpq_acme.analyses import support_gap

_AGENTS = support_gap.agents()
_WHAT = common.run_description(_AGENTS)

_WORKDIR = flags.DEFINE_string('workdir', None, f'The directory of {_WHAT} (run.json, '
                               'checkpoints/).')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 10_000, "States sampled from each behaviour policy's "
                               'episodes.')
_SAMPLES = flags.DEFINE_integer('samples', 0, 'Actor and CVAE samples a state (0: the run\'s '
                                'own: BEAR-L num_mmd_samples, what its constraint read; BCQ-L '
                                'num_sampled_actions).')
_REPLAY = flags.DEFINE_boolean('replay', True, "Replay the evaluation each checkpoint logged "
                               "(its seeds and episodes): its states make the 'policy' rows.")
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV file to append the rows to.')
_CHECKPOINTS = flags.DEFINE_string('checkpoints', None, "A directory of the run's checkpoints "
                                   '(default: its checkpoints/; e.g. its '
                                   'evaluation_checkpoints/).')


def main(argv):
  del argv
  common.run_command_line(lambda: support_gap.analyse(
      _WORKDIR.value, _DATA_DIR.value, _STATES.value, _SAMPLES.value, _REPLAY.value,
      _OUTPUT.value, _CHECKPOINTS.value))


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
