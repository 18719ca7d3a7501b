"""Do the two behaviour policies of a mixed dataset visit the same states?

    python launch/analyses/state_overlap.py --domains walker,cheetah,hopper \
        --output results/state_overlap.csv

For each domain's mixed dataset, `data.state_overlap` draws `--states` states of each
policy's episodes and reports the share of the safe policy's states whose nearest
neighbour (standardised observations) is one of the unsafe policy's, and the other way:
about 50% when the two visit one distribution, near 0 when they visit disjoint ones. A
learner that keeps to the data's support can only stitch the two where they overlap
(results/findings/v2_grid.md). The control column splits the safe policy's episodes into
even and odd ones, two draws of one distribution.
"""

import os
import sys

from absl import app
from absl import flags
from absl import logging
import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_DOMAINS = flags.DEFINE_list('domains', ['walker', 'cheetah', 'hopper'], 'Domains to measure.')
_DATASET_CONFIG = flags.DEFINE_string('dataset_config', 'full', 'Dataset config: full, small or tiny.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'TFDS data dir (default ~/tensorflow_datasets).')
_STATES = flags.DEFINE_integer('states', 4000, "States drawn from each policy's episodes.")
_OUTPUT = flags.DEFINE_string('output', None, 'Also write the figures to this CSV.')


def main(argv):
  if len(argv) > 1:
    sys.exit(f"error: unexpected arguments {' '.join(argv[1:])}")
  if not flags.FLAGS['verbosity'].present:  # TFDS's INFO lines only with --verbosity=0.
    logging.set_verbosity(logging.WARNING)
  sys.path.insert(0, _ROOT)
  import environments
  from cpq_acme.datasets import data
  from cpq_acme.utils import loggers
  from rlds_builders import mixed
  rows = []
  try:
    domains = [environments.check_domain(d) for d in _DOMAINS.value]
    for domain in domains:
      dataset_dir = mixed.build(domain, _DATASET_CONFIG.value,
                                data_dir=_DATA_DIR.value or mixed.default_data_dir())
      episodes = {s: data.load_episodes(dataset_dir, selection=s) for s in ('safe', 'unsafe')}
      states = {s: np.concatenate([e.observation for e in v]) for s, v in episodes.items()}
      safe_near_unsafe, unsafe_near_safe = data.state_overlap(
          states['safe'], states['unsafe'], size=_STATES.value)
      # The control: the safe policy's even and odd episodes, one distribution.
      halves = [np.concatenate([e.observation for e in episodes['safe'][k::2]]) for k in (0, 1)]
      control, _ = data.state_overlap(*halves, size=_STATES.value)
      rows.append({'domain': domain, 'dataset': f'mixed_{domain}/{_DATASET_CONFIG.value}',
                   'states': min(_STATES.value, *(len(v) for v in states.values())),
                   'safe_near_unsafe': safe_near_unsafe, 'unsafe_near_safe': unsafe_near_safe,
                   'control_safe_halves': control})
      print(f'mixed_{domain}/{_DATASET_CONFIG.value}: {100 * safe_near_unsafe:.1f}% of the safe '
            f'policy\'s states have an unsafe nearest neighbour, {100 * unsafe_near_safe:.1f}% '
            f'the other way (the safe policy\'s even against odd episodes: '
            f'{100 * control:.1f}%)', flush=True)
  except (environments.UnknownDomainError, mixed.DatasetConfigError, data.DatasetError) as e:
    sys.exit(f'error: {e}')
  if _OUTPUT.value:
    loggers.write_table(_OUTPUT.value, rows)
    print(f'wrote {_OUTPUT.value}')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
