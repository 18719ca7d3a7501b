"""RLDS datasets of mixed safe and unsafe behaviour on the torque-cost domains: the TFDS builder.

One TFDS builder per domain (`rlds_builders/mixed_<domain>/`, class `Builder`) subclasses
`MixedBuilder` and sets only `DOMAIN`. A dataset holds whole 1000-step episodes of the
domain's two behaviour policies, half of its transitions from each:

* `safe`: kept well under the cost limit l with a real return (version 2.0.0: SAC inside
  a torque budget, fine-tuned from the unsafe policy; 1.0.0: SAC-Lagrangian);
* `unsafe`: plain SAC, trained for return alone.

Their actions are *sampled* from the stochastic (tanh-Gaussian) policies, so that the
data covers more than each policy's mode. How an episode is generated (lock-step
rollouts, worker processes) is in `rlds_builders/rollouts.py`, the Apache Beam path in
`rlds_builders/beam.py`; this module holds the configs, the features and dataset card,
the builder, and the `build`/`dataset_dir` API of the launchers. The data depend only on
the config (its seed) and the policy files, never on the number of environments or
workers.

Build one with the TFDS CLI from the repository root:

    tfds build rlds_builders/mixed_walker --config tiny    # 4 episodes: checks a set-up
    tfds build rlds_builders/mixed_walker --config small   # about 50 episodes
    tfds build rlds_builders/mixed_walker --config full    # 2 x 10^6 transitions

(`tfds build` with no `--config` builds every config), or from Python with `build` below.
On Apache Beam (the same data, the groups of episodes spread over Beam's workers; for a
cluster name its runner, e.g. Dataflow, Flink or Spark):

    tfds build rlds_builders/mixed_walker --beam_pipeline_options=\
        "runner=DirectRunner,direct_num_workers=2,direct_running_mode=multi_processing"

Behaviour policies are read from `rlds_builders/behaviour_policies/<domain>_<kind>.npz`,
or from the directory named by the environment variable `CPQ_ACME_POLICY_DIR`, or from
the builder's `policy_dir` argument (which wins).
"""

import dataclasses
import hashlib
import importlib
import os
import sys
from typing import Dict, Optional

import numpy as np
import tensorflow_datasets as tfds

import environments
from cpq_acme.acting import behaviour_policy
from rlds_builders import beam
from rlds_builders import rollouts

POLICY_DIR_ENV = 'CPQ_ACME_POLICY_DIR'
DEFAULT_POLICY_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'behaviour_policies')
DATASET_VERSION = '2.0.0'
RELEASE_NOTES = {
    '1.0.0': 'Initial release: cheetah and walker, from the v1 behaviour policies '
             '(SAC-Lagrangian safe policies that barely moved: returns 1.1 and 17.5).',
    '2.0.0': 'New behaviour policies (v2) and hopper. Unsafe: SAC trained far longer '
             '(hopper 730k, cheetah and walker 300k environment steps; walker returns '
             '684 against v1\'s 220). Safe: SAC inside a torque budget k (the '
             'environment applies k * action, so no step costs more than k), fine-tuned '
             'from the unsafe policy, because SAC-Lagrangian safe policies collapsed to '
             'standing still at every limit tried; they now return at least 20% of the '
             'unsafe return. The thresholds l were set again from the new policies. '
             'Actions recorded are those applied (k times the policy\'s tanh output).',
}
# Defined with the rollouts; the launchers and tests read them from here too.
KINDS = rollouts.KINDS  # ('safe', 'unsafe')
EPISODE_SEED_STRIDE = rollouts.EPISODE_SEED_STRIDE
DEFAULT_NUM_ENVS = rollouts.DEFAULT_NUM_ENVS
DatasetConfigError = rollouts.DatasetConfigError

_MAX_SEED = (2**32 - 1) // EPISODE_SEED_STRIDE - 1  # dm_control seeds a RandomState (< 2^32).
_CITATION = """\
@inproceedings{xu2022constraints,
  title={Constraints Penalized Q-learning for Safe Offline Reinforcement Learning},
  author={Xu, Haoran and Zhan, Xianyuan and Zhu, Xiangyu},
  booktitle={Proceedings of the AAAI Conference on Artificial Intelligence},
  volume={36}, number={8}, pages={8753--8760}, year={2022}
}"""


def _one_line(message: str) -> str:
  return ' '.join(str(message).split())


@dataclasses.dataclass(eq=False)
class MixedConfig(tfds.core.BuilderConfig):
  """What to generate (TFDS configs cannot be frozen: tfds.core.BuilderConfig is not).

  Attributes:
    transitions_per_policy: transitions from each behaviour policy (at least this many,
      in whole episodes; exactly this many when every episode runs to the time limit,
      as in these tasks, and it is a multiple of the episode length).
    seed: fixes everything: episode k's environment seed is
      `seed * EPISODE_SEED_STRIDE + k` and its action noise comes from
      `np.random.default_rng((seed, k))`.
  """
  transitions_per_policy: int = 1_000_000
  seed: int = 0


CONFIGS = (
    MixedConfig(
        name='full', transitions_per_policy=1_000_000, seed=0,
        description='2 x 10^6 transitions: 1000 safe and 1000 unsafe 1000-step episodes '
                    '(the CPQ paper\'s dataset size); seed 0.'),
    MixedConfig(
        name='small', transitions_per_policy=25_000, seed=1,
        description='5 x 10^4 transitions: 25 safe and 25 unsafe 1000-step episodes, '
                    'for tests and quick runs; seed 1.'),
    MixedConfig(
        name='tiny', transitions_per_policy=2_000, seed=2,
        description='4 x 10^3 transitions: 2 safe and 2 unsafe 1000-step episodes, to '
                    'check a set-up or a build in seconds (the tests build it); seed 2.'),
)
CONFIG_NAMES = tuple(c.name for c in CONFIGS)


def policy_path(domain: str, kind: str, policy_dir: Optional[str] = None) -> str:
  """The behaviour policy file of `domain` and `kind` ('safe' or 'unsafe').

  The directory is `policy_dir`, else $CPQ_ACME_POLICY_DIR, else `DEFAULT_POLICY_DIR`.
  """
  directory = policy_dir or os.environ.get(POLICY_DIR_ENV) or DEFAULT_POLICY_DIR
  return os.path.join(directory, f'{domain}_{kind}.npz')


def load_policy(domain: str, kind: str,
                policy_dir: Optional[str] = None) -> behaviour_policy.BehaviourPolicy:
  """Loads and checks one behaviour policy; raises a one-line PolicyFileError."""
  path = policy_path(domain, kind, policy_dir)
  spec = environments.domain_spec(domain)
  policy = behaviour_policy.load(path, spec.observation_size, spec.action_size)
  for key, want in (('domain', domain), ('kind', kind)):
    have = policy.metadata.get(key)
    if have is not None and have != want:
      raise behaviour_policy.PolicyFileError(
          f'behaviour policy {path} has {key} {have!r}, but {want!r} was asked for')
  return policy


def _file_digest(path: str) -> str:
  with open(path, 'rb') as f:
    return hashlib.sha256(f.read()).hexdigest()


# ----------------------------------------------------------------------------------
# The TFDS builder.


def features(spec: environments.DomainSpec,
             policy_doc: str = "the behaviour policy: 'safe' or 'unsafe'",
             extra: Optional[Dict[str, tfds.features.FeatureConnector]] = None
             ) -> tfds.features.FeaturesDict:
  """The RLDS features of these datasets: the steps and the episode metadata (`extra`
  adds metadata fields, as the frontier datasets' behaviour fields)."""
  layout = ', '.join(f'{name}[{size}]' for name, size in spec.layout)
  scalar = tfds.features.Scalar
  return tfds.features.FeaturesDict({
      'steps': tfds.features.Dataset({
          'observation': tfds.features.Tensor(
              shape=(spec.observation_size,), dtype=np.float32,
              doc=f'o_i, the flat observation, in this order: {layout}'),
          'action': tfds.features.Tensor(
              shape=(spec.action_size,), dtype=np.float32,
              doc='a_i in [-1, 1], sampled from the behaviour policy; zeros on the last step'),
          'reward': scalar(np.float32,
                           doc='r_i, the task reward received after a_i; 0 on the last step'),
          'cost': scalar(np.float32,
                         doc='c_i in [0, 1], the torque cost of a_i; 0 on the last step'),
          'discount': scalar(np.float32, doc='the dm_env discount of the next timestep (1 except '
                                             'after a termination); 1 on the last step'),
          'is_first': scalar(np.bool_, doc='True on the first step'),
          'is_last': scalar(np.bool_, doc='True on the last step (the final observation)'),
          'is_terminal': scalar(np.bool_, doc='True on a last step reached by termination '
                                              '(never in these tasks: episodes end by time limit)'),
      }),
      'policy': tfds.features.Text(doc=policy_doc),
      'episode_return': scalar(np.float32, doc='sum of the rewards'),
      'episode_cost': scalar(np.float32, doc='sum of the costs'),
      'discounted_cost': scalar(np.float32, doc=f'sum_t {spec.discount}^t c_t'),
      'seed': scalar(np.int64, doc='the environment seed: environments.load(domain, seed=seed) '
                                   'and reset reproduce the episode for the same actions'),
      'episode_id': scalar(np.int64, doc='index of the episode in the dataset (unique)'),
      **(extra or {}),
  })


def dataset_card(domain: str, config: MixedConfig) -> str:
  """The dataset's description (TFDS `description`): what it holds and how it was made."""
  spec = environments.domain_spec(domain)
  dm_domain, task = environments.DOMAINS[domain]
  gears = ', '.join(f'{g:g}' for g in spec.gears)
  layout = ', '.join(f'{name}[{size}]' for name, size in spec.layout)
  episodes = -(-config.transitions_per_policy // spec.episode_length)
  return f"""\
Mixed safe/unsafe behaviour on dm_control {dm_domain}-{task} with a torque cost (RLDS).

Config `{config.name}`: {config.description or ''}
Each of the two behaviour policies contributes {config.transitions_per_policy} transitions in
whole {spec.episode_length}-step episodes ({episodes} episodes each): `safe`, SAC trained inside
a torque budget k (the environment applies k * action, so no step costs more than k;
fine-tuned from the unsafe policy) to stay well under the limit, and `unsafe`, plain SAC
trained for return alone (rlds_builders/behaviour_policies/{domain}_safe.npz and
_unsafe.npz; their metadata, with `trainer` and `action_scale` k, and SHA-256 are in this
dataset's metadata.json). Actions are sampled from the stochastic tanh-Gaussian policies
and recorded as applied (k times the tanh output for the safe policy).

Cost: c_t = mean over the {dm_domain}'s physics substeps of
sum_j |gear_j * actuator_force_j| / sum_j gear_j, in [0, 1] (gears {gears}), read from the
simulator after every substep.
Constraint: the discounted episode cost sum_t {spec.discount}^t c_t must stay at most
l = {spec.cost_threshold:g}; at a constant cost rate that is an undiscounted episode cost
of {spec.episode_cost_limit:.1f} (rate {spec.episode_cost_limit / spec.episode_length:.3f} a step).

Episodes (RLDS): {spec.episode_length} transitions give {spec.episode_length + 1} steps; step i
holds o_i, a_i, r_i, c_i (r_i and c_i received after a_i) and the discount of the next
timestep; the last step (is_last) holds the final observation with zero action, reward
and cost, discount 1 and is_terminal False (episodes end by time limit).
Observation layout ({spec.observation_size} floats): {layout}.
Episode metadata: policy, episode_return, episode_cost, discounted_cost, seed, episode_id.

Reproducibility: seed {config.seed}. Episode k has environment seed
{config.seed} * {EPISODE_SEED_STRIDE} + k and action noise
np.random.default_rng(({config.seed}, k)); safe episodes have the lower ids. The same
config and policy files give identical data, whatever the number of environments or
workers.
"""


def _under_tfds_cli() -> bool:
  """Whether this process is the `tfds` command line (so an error can end it in one line)."""
  return ('tensorflow_datasets.scripts.cli.main' in sys.modules
          and os.path.basename(sys.argv[0]) == 'tfds')


class MixedBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
  """The mixed safe/unsafe dataset of `DOMAIN`; subclasses set `DOMAIN` only.

  Besides the TFDS arguments (data_dir, config, version) it takes:
    policy_dir: directory of the `<domain>_<kind>.npz` policy files (default
      $CPQ_ACME_POLICY_DIR, else rlds_builders/behaviour_policies).
    num_envs: environments rolled out in lock-step per process (speed only).
    num_workers: rollout processes (speed only; rollouts always run in spawned worker
      processes, with the pinned matmul kernels of `rollouts.ROLLOUT_BLAS_CORE`); the
      default is one a CPU core (1 for the small and tiny configs). Ignored by a Beam build
      (`download_config.beam_runner` or `beam_options` set), where each of Beam's workers
      rolls out its groups of episodes in one such process. A script that builds must
      guard its entry point with `if __name__ == '__main__':` (launch/ scripts and `tfds
      build` do).
  """

  DOMAIN: str = None
  VERSION = tfds.core.Version(DATASET_VERSION)
  RELEASE_NOTES = RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS)
  DEFAULT_BUILDER_CONFIG_NAME = 'full'

  def __init__(self, *, policy_dir: Optional[str] = None, num_envs: Optional[int] = None,
               num_workers: Optional[int] = None, **kwargs):
    self._policy_dir = policy_dir
    self._num_envs = num_envs or DEFAULT_NUM_ENVS
    self._num_workers = num_workers
    self._use_beam = False  # Set per build by `_download_and_prepare`.
    super().__init__(**kwargs)
    # TFDS pickles a builder as its constructor arguments.
    self._original_state.update(policy_dir=policy_dir, num_envs=num_envs, num_workers=num_workers)

  def _info(self) -> tfds.core.DatasetInfo:
    spec = environments.domain_spec(self.DOMAIN)
    return tfds.core.DatasetInfo(
        builder=self,
        description=dataset_card(self.DOMAIN, self.builder_config),
        features=features(spec),
        citation=_CITATION,
        metadata=tfds.core.MetadataDict(),
    )

  def _check_config(self) -> MixedConfig:
    config = self.builder_config
    if not 0 <= config.seed <= _MAX_SEED:
      raise DatasetConfigError(f'config seed {config.seed} is outside [0, {_MAX_SEED}]')
    if config.transitions_per_policy <= 0:
      raise DatasetConfigError('transitions_per_policy must be positive')
    return config

  def policy_files(self) -> Dict[str, str]:
    """The behaviour policy files this dataset is rolled out from, by the name its
    metadata.json records them under."""
    return {kind: policy_path(self.DOMAIN, kind, self._policy_dir) for kind in KINDS}

  def _check_policies(self) -> Dict[str, str]:
    """Checks both policy files; ends a `tfds build` with one line when one is bad."""
    try:
      policies = {kind: load_policy(self.DOMAIN, kind, self._policy_dir) for kind in KINDS}
    except behaviour_policy.PolicyFileError as e:
      if _under_tfds_cli():
        raise SystemExit(f'error: {_one_line(e)}') from None
      raise
    paths = {kind: policy_path(self.DOMAIN, kind, self._policy_dir) for kind in KINDS}
    self.info.metadata.update({
        'domain': self.DOMAIN,
        'config': self.builder_config.name,
        'seed': self.builder_config.seed,
        'transitions_per_policy': self.builder_config.transitions_per_policy,
        'cost_threshold': environments.COST_THRESHOLDS[self.DOMAIN],
        'discount': environments.DISCOUNT,
        'policies': {kind: {'file': os.path.basename(paths[kind]),
                            'sha256': _file_digest(paths[kind]),
                            'metadata': policies[kind].metadata} for kind in KINDS},
    })
    return paths

  def _download_and_prepare(self, dl_manager, download_config):
    # Beam when the caller asks for it (`tfds build --beam_pipeline_options=...`, or a
    # DownloadConfig with beam_runner / beam_options); worker processes otherwise.
    self._use_beam = bool(download_config.beam_runner or download_config.beam_options)
    return super()._download_and_prepare(dl_manager, download_config)

  def _split_generators(self, dl_manager):
    del dl_manager
    self._check_config()
    paths = self._check_policies()
    if self._use_beam:
      return {'train': self._beam_examples(paths)}
    return {'train': self._generate_examples(paths)}

  def _beam_examples(self, policy_paths):
    transform, tasks = beam.beam_episodes(self.DOMAIN, self.builder_config, policy_paths,
                                     self._num_envs)
    counts = {kind: {'episodes': 0, 'transitions': 0} for kind in KINDS}
    for task in tasks:  # Every episode is whole (checked by the transform).
      counts[task.kind]['episodes'] += len(task.episode_ids)
      counts[task.kind]['transitions'] += len(task.episode_ids) * environments.EPISODE_LENGTH
    self.info.metadata['counts'] = counts
    return transform

  def _num_workers_for(self, groups: int) -> int:
    """The rollout processes for `groups` groups of episodes: the builder's `num_workers`,
    else one a core, with at least 2 groups each to pay for its start."""
    if self._num_workers is not None:
      return self._num_workers
    return max(1, min(os.cpu_count() or 1, groups // 2))

  def _generate_examples(self, policy_paths):
    groups = 2 * -(-self.builder_config.transitions_per_policy
                   // (environments.EPISODE_LENGTH * self._num_envs))
    num_workers = self._num_workers_for(groups)
    counts = {kind: {'episodes': 0, 'transitions': 0} for kind in KINDS}
    self.info.metadata['counts'] = counts  # Written with dataset_info after generation.
    for episode in rollouts.generate_episodes(self.DOMAIN, self.builder_config, policy_paths,
                                     self._num_envs, num_workers):
      counts[episode['policy']]['episodes'] += 1
      counts[episode['policy']]['transitions'] += len(episode['steps']['reward']) - 1
      yield int(episode['episode_id']), episode


# ----------------------------------------------------------------------------------
# Python API for launchers.


def builder_class(domain: str):
  """The `Builder` class of `rlds_builders/mixed_<domain>`."""
  environments.check_domain(domain)
  module = importlib.import_module(
      f'rlds_builders.mixed_{domain}.mixed_{domain}_dataset_builder')
  return module.Builder


def domain_of(builder_name: str) -> str:
  """The domain of a builder name such as 'mixed_walker'; a one-line error otherwise."""
  prefix = 'mixed_'
  domain = builder_name[len(prefix):] if builder_name.startswith(prefix) else None
  if domain not in environments.DOMAINS:
    raise DatasetConfigError(
        f'unknown dataset {builder_name!r}: choose one of '
        f"{', '.join(prefix + d for d in sorted(environments.DOMAINS))}")
  return domain


def _config_name(config: str) -> str:
  if config not in CONFIG_NAMES:
    raise DatasetConfigError(f'unknown dataset config {config!r}: choose one of '
                             f'{", ".join(CONFIG_NAMES)}')
  return config


def default_data_dir() -> str:
  """TFDS's data directory: $TFDS_DATA_DIR, else ~/tensorflow_datasets."""
  return os.environ.get('TFDS_DATA_DIR') or os.path.expanduser('~/tensorflow_datasets')


def dataset_dir(domain: str, config: str = 'full', data_dir: Optional[str] = None) -> str:
  """The directory that holds (or will hold) the prepared dataset.

  `data_dir` defaults to TFDS's ($TFDS_DATA_DIR, else ~/tensorflow_datasets); the
  result is `<data_dir>/mixed_<domain>/<config>/<DATASET_VERSION>`.
  """
  builder = builder_class(domain)(data_dir=data_dir, config=_config_name(config))
  return os.fspath(builder.data_dir)


def build(domain: str, config: str = 'full', data_dir: Optional[str] = None,
          policy_dir: Optional[str] = None, *, num_envs: Optional[int] = None,
          num_workers: Optional[int] = None, beam_options: Optional[str] = None) -> str:
  """Builds the dataset unless it is already prepared; returns its directory.

  `beam_options`, as `tfds build --beam_pipeline_options` takes them (comma separated
  Beam pipeline options without dashes, e.g. "runner=DirectRunner,direct_num_workers=2"),
  builds on Apache Beam instead of local worker processes.
  Read it back with `tfds.builder_from_directory(dir).as_dataset(split='train')`.
  """
  return prepare(builder_class(domain), f'mixed_{domain}', _config_name(config), data_dir,
                 policy_dir, num_envs=num_envs, num_workers=num_workers,
                 beam_options=beam_options)


def prepare(builder_cls, name: str, config: str, data_dir: Optional[str] = None,
            policy_dir: Optional[str] = None, *, num_envs: Optional[int] = None,
            num_workers: Optional[int] = None, beam_options: Optional[str] = None) -> str:
  """`build` for any builder class of this suite (`name` is its dataset name, for
  messages): prepares the config unless it is, refusing a dataset built from other
  policy files than there are now; returns its directory."""
  download_config = None
  if beam_options:
    apache_beam = tfds.core.lazy_imports.apache_beam
    download_config = tfds.download.DownloadConfig(
        beam_options=apache_beam.options.pipeline_options.PipelineOptions(
            flags=[f'--{option}' for option in beam_options.split(',')]))
  try:
    builder = builder_cls(data_dir=data_dir, config=config, policy_dir=policy_dir,
                          num_envs=num_envs, num_workers=num_workers)
  except behaviour_policy.PolicyFileError:
    raise
  except Exception as e:  # tfds reads an existing dataset's info here: JSON, proto, IO errors.
    where = os.path.join(data_dir or '<tfds data_dir>', name, config)
    raise DatasetConfigError(
        f'cannot read the prepared dataset {name}/{config} under {where}: '
        f'{_one_line(str(e))} (delete that folder to rebuild it)') from None
  if not builder.is_prepared():
    builder.download_and_prepare(download_config=download_config)
  else:
    _check_built_from_current_policies(builder, name, config)
  return os.fspath(builder.data_dir)


def parse_name(name: str) -> tuple:
  """(domain, config) of a dataset named as run.json and `--dataset` name it:
  'mixed_<domain>[/<config>]', config 'full' by default.

  A DSRL file ('dsrl:<path>', what `launch/local.py --dataset` also takes) or an unknown
  name is a one-line DatasetConfigError: the launchers that read a run's data back read
  this suite's RLDS datasets only.
  """
  builder_name, _, config = name.partition('/')
  if builder_name.startswith('dsrl:'):
    raise DatasetConfigError(
        f'{name} is a DSRL file, not an RLDS dataset of this suite: pass --dataset '
        f"{' or '.join('mixed_' + d for d in sorted(environments.DOMAINS))}[/<config>]")
  return domain_of(builder_name), _config_name(config or 'full')


def _check_built_from_current_policies(builder, name: str, config: str) -> None:
  """A prepared dataset must come from the policy files there are now (their SHA-256 in its
  metadata.json): training on data of replaced policies would go unnoticed otherwise."""
  recorded = (builder.info.metadata or {}).get('policies') or {}
  current = builder.policy_files()
  stale = sorted(set(recorded) ^ set(current)) if recorded else []  # Added or removed.
  for policy, path in current.items():
    want = (recorded.get(policy) or {}).get('sha256')
    if want and os.path.exists(path) and _file_digest(path) != want:
      stale.append(policy)
  if stale:
    folder = os.path.dirname(next(iter(current.values())))
    raise DatasetConfigError(
        f'the prepared dataset {name}/{config} in {os.fspath(builder.data_dir)} was '
        f'built from other {" and ".join(stale[:3])}{" and others" if len(stale) > 3 else ""} '
        f'policy files than {folder} holds now: delete that folder to rebuild it from them')
