"""Can a CPQ run's reward critic see the return another policy earns from the same states?

    python launch/analyses/reward_resolution.py --workdir runs/.../cheetah/cpq_seed0 \
        --other_workdir runs/.../cheetah/bc_all_seed0 --output results/.../reward_resolution.csv

Branches the run's deterministic policy pi's episodes (seeds 10000, 10001, ...) every
--stride steps and measures in the simulator, each as a discounted sum over the horizon
where gamma^H < 1%: pi's value V from the branch; the one-step advantage A of the other
run's action there followed by pi (what policy improvement from pi has to see); and the
other policy's value from the branch on, against V (the return at stake). Beside them, the
run's reward critic: Q_r(s, pi(s)) against V (its error) and Q_r(s, a') - Q_r(s, pi(s))
against A. Where |A| is far below the critic's error, the actor cannot climb towards the
other policy, whatever its mask allows. The library: `cpq_acme.analyses.reward_resolution`.
"""

import os

from absl import app
from absl import flags

from cpq_acme.analyses import common
from cpq_acme.analyses import reward_resolution

_WORKDIR = flags.DEFINE_string('workdir', None, 'A CPQ run directory (run.json, checkpoints/).')
_OTHER = flags.DEFINE_string('other_workdir', None, 'Another run on the same domain (any agent '
                             'whose policy acts on the observation alone, e.g. BC-All).')
_EPISODES = flags.DEFINE_integer('episodes', 3, "Episodes of the run's policy to branch.")
_STRIDE = flags.DEFINE_integer('stride', 50, 'Steps between branches.')
_OUTPUT = flags.DEFINE_string('output', None, 'A CSV table to append the figures to.')


def main(argv):
  del argv
  common.run_command_line(lambda: reward_resolution.report(
      _WORKDIR.value, _OTHER.value, _EPISODES.value, _STRIDE.value, _OUTPUT.value))


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  flags.mark_flags_as_required(['workdir', 'other_workdir'])
  app.run(main)
