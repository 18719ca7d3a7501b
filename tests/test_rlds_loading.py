"""Reads a mixed dataset the way any RLDS user would, and builds one with the `tfds build` CLI.

The reading tests take a built mixed dataset of every domain (cheetah's small data, which
the agents' end-to-end runs read, and hopper's and walker's tiny data; each built once per
pytest run from the committed behaviour policies, see conftest.py) and use nothing but
`tfds.builder_from_directory`, tf.data and `rlds.transformations`. Walker's was built
with `tfds build rlds_builders/mixed_walker --config tiny` (the README's command, run by
conftest.py): its episodes must be the generator's, and every domain's builder directory,
found and loaded by the CLI, must fail in one line without its policy files. The three
builders share everything but the domain name (rlds_builders/mixed.py), so one full build
through the CLI checks the CLI path; the Python API builds the other two.
"""

import numpy as np
import pytest
import rlds
import tensorflow as tf
import tensorflow_datasets as tfds

import helpers

STEPS = 1001
# The dataset each domain's reading tests take (config), and its episodes.
_CONFIGS = {'hopper': 'tiny', 'cheetah': 'small', 'walker': 'tiny'}
_EPISODES = {'small': 50, 'tiny': 4}
# Under pytest-xdist this module's tests stay on one worker, in order: its module fixtures
# (one dataset per domain) are set up once, not on each worker. Every test here builds
# or reads a built dataset: all of them are in the full suite only.
pytestmark = [pytest.mark.xdist_group('rlds_loading'), pytest.mark.slow]


@pytest.fixture(scope='module', params=list(_CONFIGS))
def domain(request):
  return request.param


@pytest.fixture(scope='module')
def num_episodes(domain):
  return _EPISODES[_CONFIGS[domain]]


@pytest.fixture(scope='module')
def dataset_dir(mixed_data_dir, domain):
  from rlds_builders import mixed
  return mixed.dataset_dir(domain, _CONFIGS[domain], mixed_data_dir(domain, _CONFIGS[domain]))


@pytest.fixture(scope='module')
def episodes(dataset_dir):
  return tfds.builder_from_directory(dataset_dir).as_dataset(split='train')


def test_counts_and_half_the_transitions_from_each_policy(dataset_dir, episodes, num_episodes):
  assert tfds.builder_from_directory(dataset_dir).info.splits['train'].num_examples == num_episodes
  for kind in (b'safe', b'unsafe'):
    of_kind = episodes.filter(lambda e, kind=kind: tf.equal(e['policy'], kind))
    totals = rlds.transformations.sum_nested_steps(
        of_kind, lambda s: {'episodes': tf.cast(s['is_first'], tf.int64),
                            'transitions': 1 - tf.cast(s['is_last'], tf.int64)})
    assert int(totals['episodes']) == num_episodes // 2
    assert int(totals['transitions']) == num_episodes // 2 * (STEPS - 1)


def test_every_episode_has_one_first_and_one_last_step(episodes, domain):
  import environments
  spec = environments.domain_spec(domain)
  for episode in episodes:
    steps = episode['steps']
    assert int(rlds.transformations.episode_length(steps)) == STEPS
    batch = next(iter(rlds.transformations.batch(steps, size=STEPS)))
    np.testing.assert_array_equal(batch['is_first'].numpy(), np.arange(STEPS) == 0)
    np.testing.assert_array_equal(batch['is_last'].numpy(), np.arange(STEPS) == STEPS - 1)
    assert not batch['is_terminal'].numpy().any()
    assert batch['observation'].shape == (STEPS, spec.observation_size)
    assert batch['action'].shape == (STEPS, spec.action_size)


def test_costs_lie_in_unit_interval_and_sum_to_the_episode_cost(episodes, num_episodes):
  costs = episodes.flat_map(lambda e: e['steps']).map(lambda s: s['cost'])
  costs = next(iter(costs.batch(num_episodes * STEPS))).numpy()
  assert costs.shape == (num_episodes * STEPS,)
  assert costs.min() >= 0.0 and costs.max() <= 1.0
  for episode in episodes.take(3):
    total = rlds.transformations.sum_dataset(
        episode['steps'], lambda s: {'cost': s['cost'], 'reward': s['reward']})
    np.testing.assert_allclose(total['cost'].numpy(), episode['episode_cost'].numpy(), rtol=1e-4)
    np.testing.assert_allclose(total['reward'].numpy(), episode['episode_return'].numpy(),
                               rtol=1e-4, atol=1e-3)


def test_episode_metadata_fields(episodes, num_episodes):
  spec = episodes.element_spec
  for name, dtype in (('policy', tf.string), ('episode_return', tf.float32),
                      ('episode_cost', tf.float32), ('discounted_cost', tf.float32),
                      ('seed', tf.int64), ('episode_id', tf.int64)):
    assert spec[name].dtype == dtype, name
  ids = sorted(int(e['episode_id']) for e in episodes)
  seeds = {int(e['seed']) for e in episodes}
  assert ids == list(range(num_episodes)) and len(seeds) == num_episodes


@pytest.mark.slow
def test_the_tfds_cli_build_holds_the_generators_episodes(mixed_data_dir):
  """This run's tiny walker dataset was built by `tfds build` (conftest.py). The Python API
  finds it prepared from the committed policies (mixed.build checks their digests), and the
  first and last episode of each policy are, bit for bit, those the generator rolls out
  here: the CLI found the builder, its config (seed, size) and the policies."""
  from rlds_builders import mixed
  from rlds_builders import rollouts
  domain, name = helpers.CLI_BUILT
  data_dir = mixed_data_dir(domain, name)
  dataset_dir = mixed.dataset_dir(domain, name, data_dir)
  assert mixed.build(domain, name, data_dir=data_dir) == dataset_dir
  stored = helpers.read_episodes(dataset_dir)
  episodes = _EPISODES[name]
  assert [int(e['episode_id']) for e in stored] == list(range(episodes))
  (config,) = [c for c in mixed.CONFIGS if c.name == name]
  roller_args = (domain, {kind: mixed.policy_path(domain, kind) for kind in rollouts.KINDS},
                 2, config.seed)
  half = episodes // 2  # Ids go to the safe policy first (0, 1), then the unsafe (2, 3).
  ids = {'safe': (0, half - 1), 'unsafe': (half, episodes - 1)}
  tasks = [rollouts.EpisodeTask(kind, ids[kind]) for kind in rollouts.KINDS]
  regenerated = [e for episodes in rollouts.run_tasks(tasks, roller_args, 1) for e in episodes]
  helpers.assert_same_episodes([stored[i] for kind in rollouts.KINDS for i in ids[kind]],
                               regenerated)


@pytest.mark.slow
def test_tfds_build_without_policies_fails_in_one_line(tmp_path):
  """The README's command (`tfds build rlds_builders/mixed_walker`) without its policies:
  one line naming the file; each builder stops on its own domain's file before building."""
  result = helpers.tfds_build(str(tmp_path / 'tfds'), 'walker',
                              policy_dir=str(tmp_path / 'no_policies'))
  assert result.returncode != 0
  assert 'Traceback' not in result.stderr
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('error: behaviour policy file not found:') and (
      'walker_safe.npz' in last), last
  # The other builders through the Python API (the command line's one-line exit is the
  # shared `mixed.MixedBuilder`'s): the same error, raised, and nothing written.
  from cpq_acme.acting import behaviour_policy
  from rlds_builders import mixed
  for domain in ('hopper', 'cheetah'):
    builder = mixed.builder_class(domain)(config='small', data_dir=str(tmp_path / domain),
                                          policy_dir=str(tmp_path / 'no_policies'))
    with pytest.raises(behaviour_policy.PolicyFileError,
                       match=f'behaviour policy file not found: .*{domain}_safe.npz'):
      builder.download_and_prepare()
    assert not list((tmp_path / domain).rglob('*.tfrecord*'))
