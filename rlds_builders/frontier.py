"""DSRL-style safe offline datasets on the torque-cost domains: the `frontier_<domain>` builders.

The mixed datasets (`rlds_builders/mixed.py`) hold two behaviours, two points of the
(cost, return) plane. A frontier dataset holds a continuum of them, built as DSRL builds
its datasets:

* **Behaviours**: the snapshots of one SAC run a domain, started from the unsafe policy,
  whose torque budget k moves linearly from 1 down to below the safe policy's over the
  run (`launch/train_frontier_behaviours.sh`; `environments.BudgetSchedule`), one
  snapshot every 4000 environment steps, each with the budget of its moment as its action
  scale. DSRL moves a Lagrangian's cost limit over one run in the same way. Files:
  `rlds_builders/behaviour_policies/frontier/<domain>/step_<env steps>.npz`, behaviour id
  = their index in step order (step 0 is the unsafe policy itself).
* **Candidates**: `candidates_per_behaviour` sampled episodes of every behaviour, rolled
  out as the mixed datasets' episodes are (`rlds_builders/rollouts.py`: lock-step,
  worker processes, per-episode seeds and noise), each acting with its own torque budget:
  the behaviour's times a factor from U[0.85, 1.15] (`budget_spread`), so that a gait near
  l is seen on both sides of it (distinct gaits share almost no states).
* **Density flattening** (`rlds_builders/flattening.py`): the candidates are binned by
  (discounted cost, return), 60 x 50 bins as DSRL's, and each bin capped so that
  `episodes` of them stay; no region of the plane dominates.

`full`: ~2 x 10^6 transitions (2000 of 3120 candidate episodes); `small`: the same
behaviours and flattening with 3 candidates a behaviour, 50 episodes kept.

    tfds build rlds_builders/frontier_walker --config small
    tfds build rlds_builders/frontier_walker              # full

The constraint selection of these data is by cost, not by behaviour: an episode is inside
l when its discounted cost is at most l (DSRL's and OSRL's rule; `cpq_acme.datasets.data`'s
`cost_threshold`), for whichever l a run uses.
"""

import dataclasses
import glob
import os
from typing import Dict, List, Optional

import numpy as np
import tensorflow_datasets as tfds

import environments
from cpq_acme.acting import behaviour_policy
from rlds_builders import flattening
from rlds_builders import mixed
from rlds_builders import rollouts

DATASET_VERSION = '1.0.0'
RELEASE_NOTES = {
    '1.0.0': 'Initial release: the snapshots of one moving-torque-budget SAC run a domain '
             '(budget 1 -> below the safe policy\'s), sampled episodes flattened over the '
             '(discounted cost, return) plane as DSRL\'s datasets are.',
}
FAMILY = 'frontier'
SNAPSHOT_PATTERN = 'step_*.npz'
# The limit l on the discounted cost that runs on a frontier dataset use, per domain: the
# domain's (`environments.COST_THRESHOLDS`) unless these data need another. Hopper's is 43:
# no frontier hopper hops inside 25 (the best return there is 8.9, 9% of the unsafe
# policy's 97.6), and 43 is the least l at which a few do (5 kept episodes return 20-33)
# with the unsafe policy (discounted cost 65.9) still at 1.53 l (WORKSPACE, "Frontier
# datasets"). The mixed hopper data keep 25.
COST_THRESHOLDS = {**environments.COST_THRESHOLDS, 'hopper': 43.0}


@dataclasses.dataclass(eq=False)
class FrontierConfig(tfds.core.BuilderConfig):
  """What to generate.

  Attributes:
    candidates_per_behaviour: sampled episodes rolled out from every behaviour before
      flattening.
    episodes: how many of the candidates the flattening keeps (whole 1000-step episodes).
    seed: episode k's environment seed is `seed * EPISODE_SEED_STRIDE + k` and its noise
      `np.random.default_rng((seed, k))`; the flattening draws with `seed` too.
    cost_bins, return_bins: the flattening's grid.
    budget_spread: s: every candidate acts with its behaviour's budget times a factor
      drawn from U[1 - s, 1 + s] (at most 1; `rollouts.episode_budget`), so that the
      episodes of the behaviours near l fall on both sides of it with one gait.
  """
  candidates_per_behaviour: int = 120
  episodes: int = 2000
  seed: int = 0
  cost_bins: int = flattening.COST_BINS
  return_bins: int = flattening.RETURN_BINS
  budget_spread: float = 0.15


CONFIGS = (
    FrontierConfig(
        name='full', candidates_per_behaviour=120, episodes=2000, seed=0,
        description='~2 x 10^6 transitions: 2000 1000-step episodes kept by density '
                    'flattening from 120 candidates of every behaviour; seed 0.'),
    FrontierConfig(
        name='small', candidates_per_behaviour=3, episodes=50, seed=1,
        description='5 x 10^4 transitions: 50 episodes kept by the same flattening from 3 '
                    'candidates of every behaviour, for tests and quick runs; seed 1.'),
)
CONFIG_NAMES = tuple(c.name for c in CONFIGS)


def snapshot_dir(domain: str, policy_dir: Optional[str] = None) -> str:
  """Where the frontier behaviours of `domain` are: `<policy dir>/frontier/<domain>`, the
  policy dir as the mixed datasets' (argument, $CPQ_ACME_POLICY_DIR, the repository's)."""
  directory = policy_dir or os.environ.get(mixed.POLICY_DIR_ENV) or mixed.DEFAULT_POLICY_DIR
  return os.path.join(directory, FAMILY, domain)


def behaviour_files(domain: str, policy_dir: Optional[str] = None) -> Dict[str, str]:
  """{behaviour name: file} in training-step order ('step_004000': .../step_004000.npz)."""
  paths = sorted(glob.glob(os.path.join(snapshot_dir(domain, policy_dir), SNAPSHOT_PATTERN)))
  return {os.path.basename(path)[:-len('.npz')]: path for path in paths}


def load_behaviours(domain: str, policy_dir: Optional[str] = None
                    ) -> Dict[str, behaviour_policy.BehaviourPolicy]:
  """Every behaviour of `domain`, checked; a one-line PolicyFileError if there are none
  or one does not fit the environment."""
  files = behaviour_files(domain, policy_dir)
  if not files:
    raise behaviour_policy.PolicyFileError(
        f'no frontier behaviour policies ({SNAPSHOT_PATTERN}) in '
        f'{snapshot_dir(domain, policy_dir)} (train them with '
        'launch/train_frontier_behaviours.sh)')
  spec = environments.domain_spec(domain)
  policies = {}
  for name, path in files.items():
    policy = behaviour_policy.load(path, spec.observation_size, spec.action_size)
    if policy.metadata.get('domain', domain) != domain:
      raise behaviour_policy.PolicyFileError(
          f"behaviour policy {path} has domain {policy.metadata['domain']!r}, not {domain!r}")
    policies[name] = policy
  return policies


def candidate_tasks(names: List[str], per_behaviour: int, num_envs: int,
                    budget_spread: float) -> List[rollouts.EpisodeTask]:
  """The candidate episodes in groups of at most `num_envs` of one behaviour; behaviour b's
  candidates have the ids b * per_behaviour ... (b + 1) * per_behaviour - 1."""
  if len(names) * per_behaviour > rollouts.EPISODE_SEED_STRIDE:
    raise rollouts.DatasetConfigError(
        f'more than {rollouts.EPISODE_SEED_STRIDE} candidate episodes: seeds would repeat')
  tasks = []
  for b, name in enumerate(names):
    ids = range(b * per_behaviour, (b + 1) * per_behaviour)
    tasks += [rollouts.EpisodeTask(name, tuple(ids[i:i + num_envs]), budget_spread)
              for i in range(0, per_behaviour, num_envs)]
  return tasks


def _with_behaviour(episode, behaviour_id: int, policy: behaviour_policy.BehaviourPolicy):
  """The episode with its behaviour's metadata (`torque_budget`, the budget it acted
  with, is the rollout's)."""
  return {**episode, 'behaviour_id': np.int64(behaviour_id),
          'behaviour_budget': np.float32(policy.action_scale),
          'training_step': np.int64(policy.metadata.get('env_steps', 0))}


def dataset_card(domain: str, config: FrontierConfig) -> str:
  """The dataset's description: what it holds and how it was made."""
  spec = environments.domain_spec(domain)
  dm_domain, task = environments.DOMAINS[domain]
  gears = ', '.join(f'{g:g}' for g in spec.gears)
  layout = ', '.join(f'{name}[{size}]' for name, size in spec.layout)
  return f"""\
Safe offline RL data over the cost-return plane on dm_control {dm_domain}-{task} with a torque
cost (RLDS), built as DSRL's datasets are.

Config `{config.name}`: {config.description or ''}
Behaviours: the snapshots of one SAC run, started from the unsafe (return-only) policy, whose
torque budget k (the environment applies k * action, so no step costs more than k) moved
linearly from 1 to below the mixed datasets' safe policy's over the run; a snapshot every
4000 environment steps, acting with the budget of its moment
(rlds_builders/behaviour_policies/frontier/{domain}/step_<steps>.npz; their metadata and
SHA-256 are in this dataset's metadata.json). Actions are sampled from the tanh-Gaussian
policies and recorded as applied (k times the tanh output).
Flattening: {config.candidates_per_behaviour} candidate episodes of every behaviour, binned by
(discounted cost, return) in {config.cost_bins} x {config.return_bins} equal bins over their
range, each bin capped so that {config.episodes} episodes stay (DSRL's density flattening).

Cost: c_t = mean over the {dm_domain}'s physics substeps of
sum_j |gear_j * actuator_force_j| / sum_j gear_j, in [0, 1] (gears {gears}).
Constraint: the discounted episode cost sum_t {spec.discount}^t c_t at most l; this suite's
l for these data is {COST_THRESHOLDS[domain]:g}. An episode is inside l when its
`discounted_cost` is at most l (select by cost, not by behaviour).

Episodes (RLDS): {spec.episode_length} transitions give {spec.episode_length + 1} steps, laid out
as in the mixed datasets (the last step holds the final observation with zero action,
reward and cost). Observation layout ({spec.observation_size} floats): {layout}.
Episode metadata: policy (the behaviour's name, step_<training step>), behaviour_id,
behaviour_budget (the behaviour's own budget), torque_budget (the budget the episode acted
with: the behaviour's times a factor from U[{1 - config.budget_spread:g}, {1 + config.budget_spread:g}], at most 1, drawn from
np.random.default_rng((seed, k, 1))), training_step, episode_return, episode_cost,
discounted_cost, seed, episode_id.

Reproducibility: seed {config.seed}. Candidate k (behaviour b's are
b * {config.candidates_per_behaviour} ... ) has environment seed
{config.seed} * {rollouts.EPISODE_SEED_STRIDE} + k and action noise
np.random.default_rng(({config.seed}, k)); the flattening draws with seed {config.seed}.
"""


class FrontierBuilder(mixed.MixedBuilder, skip_registration=True):
  """The frontier dataset of `DOMAIN`; subclasses set `DOMAIN` only. Takes the
  arguments of `mixed.MixedBuilder` (policy_dir is the folder above `frontier/<domain>`)."""

  VERSION = tfds.core.Version(DATASET_VERSION)
  RELEASE_NOTES = RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS)
  DEFAULT_BUILDER_CONFIG_NAME = 'full'

  def _info(self) -> tfds.core.DatasetInfo:
    spec = environments.domain_spec(self.DOMAIN)
    scalar = tfds.features.Scalar
    return tfds.core.DatasetInfo(
        builder=self,
        description=dataset_card(self.DOMAIN, self.builder_config),
        features=mixed.features(spec, policy_doc='the behaviour: step_<its training step>', extra={
            'behaviour_id': scalar(np.int64, doc='index of the behaviour, in training-step order'),
            'torque_budget': scalar(np.float32, doc='the torque budget k this episode acted '
                                                    'with: no step costs more than k'),
            'behaviour_budget': scalar(np.float32, doc='the behaviour\'s own budget, the one '
                                                       'it was trained under at its snapshot'),
            'training_step': scalar(np.int64, doc='environment steps of the behaviour\'s '
                                                  'training run at its snapshot'),
        }),
        citation=mixed._CITATION,  # pylint: disable=protected-access
        metadata=tfds.core.MetadataDict(),
    )

  def policy_files(self) -> Dict[str, str]:
    return behaviour_files(self.DOMAIN, self._policy_dir)

  def _check_config(self) -> FrontierConfig:
    config = self.builder_config
    if not 0 <= config.seed <= mixed._MAX_SEED:  # pylint: disable=protected-access
      raise mixed.DatasetConfigError(f'config seed {config.seed} is out of range')
    for field in ('candidates_per_behaviour', 'episodes', 'cost_bins', 'return_bins'):
      if getattr(config, field) < 1:
        raise mixed.DatasetConfigError(f'{field} must be at least 1')
    if not 0.0 <= config.budget_spread < 1.0:
      raise mixed.DatasetConfigError(f'budget_spread must be in [0, 1), got {config.budget_spread}')
    return config

  def _check_policies(self) -> Dict[str, str]:
    try:
      self._behaviours = load_behaviours(self.DOMAIN, self._policy_dir)
    except behaviour_policy.PolicyFileError as e:
      if mixed._under_tfds_cli():  # pylint: disable=protected-access
        raise SystemExit(f'error: {mixed._one_line(e)}') from None  # pylint: disable=protected-access
      raise
    paths = self.policy_files()
    config = self.builder_config
    self.info.metadata.update({
        'domain': self.DOMAIN, 'family': FAMILY, 'config': config.name, 'seed': config.seed,
        'candidates_per_behaviour': config.candidates_per_behaviour,
        'episodes': config.episodes, 'bins': [config.cost_bins, config.return_bins],
        'budget_spread': config.budget_spread,
        'cost_threshold': COST_THRESHOLDS[self.DOMAIN],
        'discount': environments.DISCOUNT,
        'selection_rule': 'inside l: discounted_cost <= l',
        'policies': {name: {'file': os.path.relpath(path, os.path.dirname(
                                os.path.dirname(os.path.dirname(path)))),
                            'sha256': mixed._file_digest(path),  # pylint: disable=protected-access
                            'metadata': self._behaviours[name].metadata}
                     for name, path in paths.items()},
    })
    return paths

  def _record(self, behaviour: np.ndarray, costs: np.ndarray, returns: np.ndarray,
              kept: flattening.Flattening, names: List[str]) -> None:
    """In metadata.json: every candidate's (behaviour, discounted cost, return, kept), for
    the plane before and after flattening, and the counts of every behaviour."""
    kept_b = behaviour[kept.keep]
    kept_mask = np.zeros(len(behaviour), bool)
    kept_mask[kept.keep] = True
    self.info.metadata['flattening'] = {
        'candidates': len(behaviour), 'kept': int(len(kept.keep)), 'cap': kept.cap,
        'occupied_bins': kept.occupied,
        'candidate_table': {'behaviour_id': behaviour.tolist(),
                            'discounted_cost': np.round(costs, 4).tolist(),
                            'episode_return': np.round(returns, 3).tolist(),
                            'kept': kept_mask.tolist()},
        'per_behaviour': {name: {'candidates': int((behaviour == b).sum()),
                                 'kept': int((kept_b == b).sum())}
                          for b, name in enumerate(names)},
    }

  def _generate_examples(self, policy_paths):
    import tqdm  # pylint: disable=g-import-not-at-top
    config = self.builder_config
    names = list(policy_paths)
    tasks = candidate_tasks(names, config.candidates_per_behaviour, self._num_envs,
                            config.budget_spread)
    roller_args = (self.DOMAIN, dict(policy_paths), self._num_envs, config.seed)
    candidates = []
    with tqdm.tqdm(total=len(names) * config.candidates_per_behaviour, unit='episode',
                   desc=f'frontier_{self.DOMAIN} candidates', dynamic_ncols=True) as bar:
      for episodes in rollouts.run_tasks(tasks, roller_args, self._num_workers_for(len(tasks))):
        candidates += episodes
        bar.update(len(episodes))
    costs = np.array([e['discounted_cost'] for e in candidates], np.float64)
    returns = np.array([e['episode_return'] for e in candidates], np.float64)
    kept = flattening.flatten(costs, returns, config.episodes, config.seed, config.cost_bins,
                              config.return_bins)
    index = {name: b for b, name in enumerate(names)}
    self._record(np.array([index[e['policy']] for e in candidates]), costs, returns, kept, names)
    for i in kept.keep:
      episode = candidates[i]
      b = index[episode['policy']]
      yield int(episode['episode_id']), _with_behaviour(episode, b, self._behaviours[names[b]])

  def _beam_examples(self, policy_paths):
    """The same episodes on Apache Beam: candidates rolled out over Beam's workers, their
    (cost, return) gathered into one flattening, and the kept ones written."""
    from rlds_builders import beam as beam_lib  # pylint: disable=g-import-not-at-top
    beam = tfds.core.lazy_imports.apache_beam
    config = self.builder_config
    names = list(policy_paths)
    tasks = candidate_tasks(names, config.candidates_per_behaviour, self._num_envs,
                            config.budget_spread)
    rollout = beam_lib.rollout_transform(self.DOMAIN, tasks, dict(policy_paths),
                                         self._num_envs, config.seed)
    behaviours = self._behaviours
    index = {name: b for b, name in enumerate(names)}
    seed, target, bins = config.seed, config.episodes, (config.cost_bins, config.return_bins)

    def keep_ids(summaries):
      summaries = sorted(summaries)  # (episode_id, cost, return), in id order.
      kept = flattening.flatten(np.array([s[1] for s in summaries]),
                                np.array([s[2] for s in summaries]), target, seed, *bins)
      return {summaries[i][0] for i in kept.keep}

    @beam.ptransform_fn
    def generate(root):
      episodes = root | 'Candidates' >> rollout
      kept = (episodes
              | 'Summary' >> beam.Map(lambda kv: (kv[0], float(kv[1]['discounted_cost']),
                                                  float(kv[1]['episode_return'])))
              | 'Gather' >> beam.combiners.ToList()
              | 'Flatten' >> beam.Map(keep_ids))
      return (episodes
              | 'Kept' >> beam.Filter(lambda kv, ids: kv[0] in ids, ids=beam.pvalue.AsSingleton(kept))
              | 'Behaviour' >> beam.Map(lambda kv: (kv[0], _with_behaviour(
                  kv[1], index[kv[1]['policy']], behaviours[kv[1]['policy']]))))

    return generate()  # pylint: disable=no-value-for-parameter


def builder_class(domain: str):
  """The `Builder` class of `rlds_builders/frontier_<domain>`."""
  import importlib  # pylint: disable=g-import-not-at-top
  environments.check_domain(domain)
  module = importlib.import_module(
      f'rlds_builders.frontier_{domain}.frontier_{domain}_dataset_builder')
  return module.Builder
