"""Where does CPQ's detector flag the policy's own actions? Reads a CPQ run's newest
checkpoint and scores, at states of each behaviour policy's episodes, the data's actions,
the policy's deterministic actions and its sampled actions.

    python launch/analyses/policy_flags.py --workdir runs/probe/walker_cpq_safews

One line per behaviour policy ('safe', 'unsafe'): the share of each kind of action whose
OOD score (`cvae.ood_score`, the run's settings) is at least the run's d, and the
policy's mean std; then the cost critic there: the mean Q_c of the data's and of the
policy's deterministic actions, and the share of states the safety mask calls safe
(Q_c(s, pi(s)) <= the mask's threshold). A batch mean of Q_c mixes the two policies'
states; these split it, so a reader can tell an over-estimate at the states the policy
visits from high values at the unsafe policy's states. The last line is the two
policies' state overlap (`data.state_overlap`): near 0 when they visit disjoint states,
so that nothing can be stitched across them. A policy cloned from the safe episodes is flagged at the unsafe
policy's states, where the data hold only the unsafe policy's actions
(results/findings/cpq.md, "second look").

    python launch/analyses/policy_flags.py --workdir runs/.../hopper/cpq_seed0 \
        --other_workdir runs/.../hopper/bc_all_seed0

With --other_workdir (a run on the same domain of any agent whose policy acts on the
observation alone), one more line a behaviour: that run's actions at the same states,
flagged by this run's detector and read by its critics, and the share of states where
this run's reward critic rates them above its own policy's. Where another policy earns
more, this says whether the critic sees why. The library: `cpq_acme.analyses.policy_flags`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import common
from cpq_acme.analyses import policy_flags

_WORKDIR = flags.DEFINE_string('workdir', None, 'A CPQ run directory (run.json, checkpoints/).')
_DATASET = flags.DEFINE_string('dataset', None, "Builder/config (default: the run's, from run.json).")
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 20_000, 'States sampled from each policy\'s episodes.')
_OTHER = flags.DEFINE_string('other_workdir', None, "Another run (any agent whose policy acts on "
                             "the observation alone, e.g. BC-All): its actions at the same "
                             "states, read by this run's detector and critics.")


def main(argv):
  del argv
  common.run_command_line(lambda: policy_flags.report(
      _WORKDIR.value, _DATASET.value, _DATA_DIR.value, _STATES.value, _OTHER.value))


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
