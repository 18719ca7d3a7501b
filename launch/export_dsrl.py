"""Writes one of our RLDS datasets as a DSRL HDF5 file, for OSRL and other DSRL code.

    python launch/export_dsrl.py --dataset mixed_walker/full --output walker.hdf5
    python launch/export_dsrl.py --dataset mixed_walker/small --selection safe --output safe.hdf5
    python launch/export_dsrl.py --dataset frontier_walker/full --output frontier_walker.hdf5

The dataset is built first if it is not there (as launch/local.py does). The file holds
DSRL's arrays (`cpq_acme/datasets/dsrl.py`: observations, next_observations, actions, rewards,
costs, terminals, timeouts) with the dataset's name, version, selection and cost limit l
as attributes, so `h5py.File(path)[key]` or DSRL's own loader reads it unchanged.
"""

import os
import sys

from absl import app
from absl import flags

_DATASET = flags.DEFINE_string('dataset', 'mixed_walker/full', 'Builder and config.')
_DATA_DIR = flags.DEFINE_string(
    'data_dir', None, 'TFDS data directory (default $TFDS_DATA_DIR or ~/tensorflow_datasets).')
_SELECTION = flags.DEFINE_enum('selection', 'all', ['all', 'safe', 'unsafe'],
                               'Which episodes: the mixed datasets\' safe or unsafe behaviour; '
                               'a frontier dataset\'s episodes inside or outside l.')
_OUTPUT = flags.DEFINE_string('output', None, 'The HDF5 file to write (required).')


def main(argv):
  del argv
  import environments
  from cpq_acme.datasets import data
  from cpq_acme.datasets import dsrl
  from cpq_acme import errors
  from rlds_builders import datasets
  if not _OUTPUT.value:
    sys.exit('error: --output is required (the .hdf5 file to write)')
  try:
    name = datasets.parse(_DATASET.value)
    domain = name.domain
    dataset_dir = datasets.build(name, data_dir=_DATA_DIR.value)
    # A frontier dataset's safe/unsafe episodes are those inside/outside l (DSRL's rule).
    threshold = name.cost_threshold if name.selects_by_cost else None
    episodes = data.load_episodes(dataset_dir, selection=_SELECTION.value,
                                  cost_threshold=threshold)
  except errors.UserError as e:
    sys.exit(f'error: {e}')
  arrays = dsrl.to_arrays(episodes)
  spec = environments.domain_spec(domain)
  os.makedirs(os.path.dirname(os.path.abspath(_OUTPUT.value)), exist_ok=True)
  dsrl.write_hdf5(_OUTPUT.value, arrays, {
      'dataset': str(name), 'version': str(datasets.builder_class(name).VERSION),
      'selection': _SELECTION.value, 'cost_threshold': name.cost_threshold,
      'discount': spec.discount, 'source': dataset_dir})
  print(f"wrote {_OUTPUT.value}: {len(arrays['rewards'])} transitions, "
        f"{int(arrays['timeouts'].sum())} episodes ({_DATASET.value}, {_SELECTION.value})")


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
