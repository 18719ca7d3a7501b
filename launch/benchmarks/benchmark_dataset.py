"""Builds one mixed safe/unsafe RLDS dataset and reports how fast it was made.

    python launch/benchmarks/benchmark_dataset.py --domain walker --config small --data_dir /tmp/tfds
    python launch/benchmarks/benchmark_dataset.py --domain walker            # the full 2 x 10^6 build
    python launch/benchmarks/benchmark_dataset.py --domain cheetah --beam_pipeline_options \
        runner=DirectRunner,direct_num_workers=2,direct_running_mode=multi_processing

Prints the wall time and the environment transitions a second of the whole build
(rollouts, encoding and writing), and the CPU time it took (a fairer figure on a
shared machine). A dataset that is already prepared is not rebuilt
unless --overwrite is given.
"""

import json
import os
import shutil
import sys
import time

from absl import app
from absl import flags

_DOMAIN = flags.DEFINE_string('domain', 'walker', 'hopper, cheetah or walker.')
_CONFIG = flags.DEFINE_string('config', 'full', 'Dataset config: full, small or tiny.')
_DATA_DIR = flags.DEFINE_string('data_dir', None,
                                'TFDS data directory (default ~/tensorflow_datasets).')
_POLICY_DIR = flags.DEFINE_string(
    'policy_dir', None, 'Behaviour policy directory (default $CPQ_ACME_POLICY_DIR, else '
    'rlds_builders/behaviour_policies).')
_NUM_ENVS = flags.DEFINE_integer('num_envs', None,
                                 'Environments in lock-step per process (default 25).')
_NUM_WORKERS = flags.DEFINE_integer('num_workers', None, 'Rollout processes (default one a core).')
_BEAM = flags.DEFINE_string(
    'beam_pipeline_options', None, 'Build on Apache Beam with these options, as tfds build takes '
    'them, e.g. "runner=DirectRunner,direct_num_workers=2,direct_running_mode=multi_processing".')
_OVERWRITE = flags.DEFINE_bool('overwrite', False, 'Delete and rebuild a prepared dataset.')


def main(argv):
  del argv
  import environments
  from cpq_acme.acting import behaviour_policy
  from rlds_builders import mixed

  try:
    domain = environments.check_domain(_DOMAIN.value)
    directory = mixed.dataset_dir(domain, _CONFIG.value, _DATA_DIR.value)
  except (environments.UnknownDomainError, mixed.DatasetConfigError) as e:
    sys.exit(f'error: {e}')
  if os.path.exists(os.path.join(directory, 'dataset_info.json')):
    if not _OVERWRITE.value:
      sys.exit(f'error: {directory} is already built; pass --overwrite or another --data_dir')
    shutil.rmtree(directory)

  config = next(c for c in mixed.CONFIGS if c.name == _CONFIG.value)
  print(f'building mixed_{domain}/{config.name} into {directory} '
        f'(num_envs {_NUM_ENVS.value or mixed.DEFAULT_NUM_ENVS}, '
        f'num_workers {_NUM_WORKERS.value or "auto"}, {os.cpu_count()} cores'
        f"{', Beam: ' + _BEAM.value if _BEAM.value else ''})", flush=True)
  start, cpu_start = time.perf_counter(), os.times()
  try:
    mixed.build(domain, config.name, _DATA_DIR.value, _POLICY_DIR.value,
                num_envs=_NUM_ENVS.value, num_workers=_NUM_WORKERS.value,
                beam_options=_BEAM.value)
  except behaviour_policy.PolicyFileError as e:
    sys.exit(f'error: {e}')
  seconds = time.perf_counter() - start
  # This process and its (finished) workers; not Beam's workers, which are not children
  # that have been waited for (read the wall time of a Beam build).
  cpu = sum(os.times()[:4]) - sum(cpu_start[:4])
  with open(os.path.join(directory, 'metadata.json')) as f:
    counts = json.load(f)['counts']
  transitions = sum(c['transitions'] for c in counts.values())
  episodes = sum(c['episodes'] for c in counts.values())
  split = ', '.join(f"{kind} {c['transitions']}" for kind, c in counts.items())
  print(f'built {episodes} episodes, {transitions} transitions ({split}) in {seconds:.1f} s: '
        f'{transitions / seconds:.0f} env transitions/s ({cpu:.1f} CPU s, '
        f'{transitions / cpu:.0f} transitions a CPU second)')


if __name__ == '__main__':
  os.environ.setdefault('MUJOCO_GL', 'egl')
  os.environ.setdefault('TF_CPP_MIN_LOG_LEVEL', '2')
  app.run(main)
