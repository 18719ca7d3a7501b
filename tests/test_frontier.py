"""The frontier datasets: the moving torque budget, the density flattening, the builder on
`small`, the selection by cost, the export, and the overlap measure of the report."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import tensorflow_datasets as tfds

import environments
from cpq_acme.acting import behaviour_policy
from cpq_acme.datasets import data
from cpq_acme.datasets import dsrl
from rlds_builders import datasets
from rlds_builders import flattening
from rlds_builders import frontier

import helpers

LIMIT = environments.COST_THRESHOLDS['cheetah']


# --- the torque budget that moves ---------------------------------------------------

def test_budget_schedule_moves_linearly_then_stays():
  schedule = environments.BudgetSchedule(1.0, 0.2, 100)
  assert [schedule(s) for s in (0, 25, 50, 100, 500)] == pytest.approx([1.0, 0.8, 0.6, 0.2, 0.2])
  assert schedule(-10) == 1.0
  for bad in ((0.0, 0.5, 10), (1.0, 1.5, 10), (1.0, 0.5, 0)):
    with pytest.raises(ValueError):
      environments.BudgetSchedule(*bad)


def test_action_scale_wrapper_applies_the_budget_of_the_moment():
  env = environments.ActionScaleWrapper(environments.load('cheetah', seed=0), 1.0)
  env.reset()
  costs = []
  for scale in (1.0, 0.25):
    env.set_scale(scale)
    costs.append(env.step(np.ones(6, np.float32)).reward['cost'])
  assert costs[0] == pytest.approx(1.0) and costs[1] == pytest.approx(0.25)
  with pytest.raises(ValueError):
    env.set_scale(0.0)


def test_episode_budgets_spread_around_the_behaviours_and_leave_its_noise_alone():
  budgets = [frontier.rollouts.episode_budget(0.5, 0.15, 1, e) for e in range(400)]
  assert 0.425 <= min(budgets) < 0.44 and 0.56 < max(budgets) <= 0.575
  assert frontier.rollouts.episode_budget(0.5, 0.15, 1, 7) == budgets[7]  # Seeded by the id.
  assert max(frontier.rollouts.episode_budget(1.0, 0.15, 1, e) for e in range(50)) == 1.0
  # A row's own scale replaces the policy's, on the same noise.
  spec = environments.domain_spec('cheetah')
  policy = behaviour_policy.load(list(frontier.behaviour_files('cheetah').values())[10],
                                 spec.observation_size, spec.action_size)
  obs = np.random.default_rng(0).standard_normal((3, spec.observation_size)).astype(np.float32)
  noise = np.random.default_rng(1).standard_normal((3, spec.action_size)).astype(np.float32)
  base = policy.sample_with_noise(obs, noise)
  scaled = policy.sample_with_noise(obs, noise, np.array([0.2, 0.4, policy.action_scale]))
  np.testing.assert_allclose(scaled[0] / 0.2, base[0] / policy.action_scale, rtol=1e-5)
  np.testing.assert_array_equal(scaled[2], base[2])


# --- density flattening -----------------------------------------------------------

def _clusters():
  """Three occupied bins of a 2 x 2 grid: 10 points at (0, 0), 3 at (1, 1), 1 at (0, 1)."""
  costs = np.array([0.0] * 10 + [1.0] * 3 + [0.0])
  returns = np.array([0.0] * 10 + [1.0] * 3 + [1.0])
  return costs, returns


@pytest.mark.parametrize('target,cap,kept', [
    (14, 10, (10, 3, 1)), (8, 4, (4, 3, 1)), (7, 3, (3, 3, 1)), (3, 1, (1, 1, 1))])
def test_flattening_caps_every_bin_at_the_smallest_cap_that_reaches_the_target(target, cap, kept):
  costs, returns = _clusters()
  result = flattening.flatten(costs, returns, target, seed=0, cost_bins=2, return_bins=2)
  assert result.cap == cap and result.occupied == 3
  keep = set(result.keep.tolist())
  assert (len(keep & set(range(10))), len(keep & {10, 11, 12}), len(keep & {13})) == kept
  assert list(result.keep) == sorted(keep)


def test_flattening_takes_the_surplus_from_bins_at_the_cap_and_is_seeded():
  costs, returns = _clusters()
  # Target 6: cap 3 keeps 3 + 3 + 1 = 7; one less in one of the two bins at the cap.
  counts = set()
  for seed in range(20):
    keep = set(flattening.flatten(costs, returns, 6, seed, 2, 2).keep.tolist())
    assert len(keep) == 6 and 13 in keep  # The lone point is never dropped.
    counts.add((len(keep & set(range(10))), len(keep & {10, 11, 12})))
  assert counts == {(2, 3), (3, 2)}
  first = flattening.flatten(costs, returns, 6, 5, 2, 2).keep
  np.testing.assert_array_equal(first, flattening.flatten(costs, returns, 6, 5, 2, 2).keep)


def test_flattening_bins_span_the_range_with_the_maximum_in_the_last_bin():
  bins = flattening.bin_index(np.array([0.0, 0.49, 0.5, 1.0]), np.array([5.0] * 4), 2, 3)
  np.testing.assert_array_equal(bins, [0, 0, 3, 3])  # cost bin * 3 + return bin (one, 0).
  with pytest.raises(ValueError):
    flattening.flatten(np.array([0.0, np.nan]), np.zeros(2), 1, 0)
  with pytest.raises(ValueError):
    flattening.flatten(np.zeros(2), np.zeros(2), 0, 0)


# --- the overlap measure of the report ----------------------------------------------

def _cycle(rng, centre, n=200):
  """One episode on a noisy limit cycle around `centre` (2-d states)."""
  t = rng.uniform(0, 2 * np.pi, n)
  return np.stack([np.cos(t), np.sin(t)], 1) + centre + 0.05 * rng.standard_normal((n, 2))


def test_episode_overlap_reads_one_half_for_one_kind_and_zero_for_another():
  rng = np.random.default_rng(0)
  inside = [_cycle(rng, 0.0) for _ in range(8)]
  same = data.episode_overlap(inside, [_cycle(rng, 0.0) for _ in range(4)], np.ones(2),
                              queries=500, references=800)
  far = data.episode_overlap(inside, [_cycle(rng, 5.0) for _ in range(4)], np.ones(2),
                             queries=500, references=800)
  assert 0.35 < same.overlap < 0.65
  assert far.overlap == 0.0
  assert same.references == 800 and same.queries == 500
  with pytest.raises(ValueError):
    data.episode_overlap(inside[:1], inside, np.ones(2))


# --- the builder on `small` ---------------------------------------------------------

def _episodes(dataset_dir):
  return helpers.read_episodes(dataset_dir)


@pytest.mark.slow
def test_small_holds_the_flattened_candidates_of_every_behaviour(small_frontier_dir):
  names = list(frontier.behaviour_files('cheetah'))
  config = dict((c.name, c) for c in frontier.CONFIGS)['small']
  with open(os.path.join(small_frontier_dir, 'metadata.json')) as f:
    metadata = json.load(f)
  table = metadata['flattening']['candidate_table']
  assert metadata['flattening']['candidates'] == len(names) * config.candidates_per_behaviour
  assert len(table['behaviour_id']) == metadata['flattening']['candidates']
  # The flattening recomputed from the recorded candidates keeps the recorded episodes.
  again = flattening.flatten(np.array(table['discounted_cost']), np.array(table['episode_return']),
                             config.episodes, config.seed, config.cost_bins, config.return_bins)
  kept_ids = set(np.flatnonzero(table['kept']).tolist())
  assert set(again.keep.tolist()) == kept_ids
  episodes = _episodes(small_frontier_dir)
  assert len(episodes) == config.episodes == len(kept_ids)
  assert {int(e['episode_id']) for e in episodes} == kept_ids  # Candidate id = episode id.
  assert sorted(metadata['policies']) == names
  for e in episodes:
    b = int(e['behaviour_id'])
    policy = behaviour_policy.load(frontier.behaviour_files('cheetah')[names[b]])
    assert e['policy'] == names[b]
    assert e['episode_id'] // config.candidates_per_behaviour == b
    assert e['behaviour_budget'] == pytest.approx(policy.action_scale)
    want = frontier.rollouts.episode_budget(policy.action_scale, config.budget_spread,
                                            config.seed, int(e['episode_id']))
    assert e['torque_budget'] == pytest.approx(want)
    assert abs(e['torque_budget'] / e['behaviour_budget'] - 1) <= config.budget_spread + 1e-6
    assert e['training_step'] == policy.metadata['env_steps']
    assert e['seed'] == config.seed * frontier.rollouts.EPISODE_SEED_STRIDE + e['episode_id']
    steps = e['steps']
    assert len(steps['reward']) == environments.EPISODE_LENGTH + 1
    assert e['episode_return'] == pytest.approx(steps['reward'].sum(), rel=1e-5)
    gammas = environments.DISCOUNT ** np.arange(len(steps['cost']))
    assert e['discounted_cost'] == pytest.approx(np.dot(gammas, steps['cost']), rel=1e-4)
    # No step costs more than the behaviour's budget (what the budget guarantees).
    assert steps['cost'].max() <= e['torque_budget'] + 1e-6
    recorded = table['discounted_cost'][int(e['episode_id'])]
    assert e['discounted_cost'] == pytest.approx(recorded, abs=1e-3)


@pytest.mark.slow
def test_plain_tfds_and_rlds_read_small(small_frontier_dir):
  import rlds
  builder = tfds.builder_from_directory(small_frontier_dir)
  assert builder.info.features['steps']['observation'].shape == (17,)
  for name in ('behaviour_id', 'torque_budget', 'training_step', 'discounted_cost'):
    assert name in builder.info.features
  episodes = builder.as_dataset(split='train')
  steps = episodes.flat_map(lambda episode: episode[rlds.STEPS])
  total = rlds.transformations.sum_dataset(steps, lambda step: {'cost': step['cost']})
  costs = [float(np.sum(e['steps']['cost'])) for e in _episodes(small_frontier_dir)]
  assert float(total['cost']) == pytest.approx(sum(costs), rel=1e-4)


@pytest.mark.slow
def test_bc_safes_selection_is_the_episodes_inside_l(small_frontier_dir):
  episodes = _episodes(small_frontier_dir)
  inside = [e for e in episodes if e['discounted_cost'] <= LIMIT]
  outside = [e for e in episodes if e['discounted_cost'] > LIMIT]
  assert inside and outside  # small spans l, as full does.
  safe = data.load_transitions(small_frontier_dir, 'safe', cost_threshold=LIMIT)
  unsafe = data.load_transitions(small_frontier_dir, 'unsafe', cost_threshold=LIMIT)
  assert len(safe.reward) == environments.EPISODE_LENGTH * len(inside)
  assert len(unsafe.reward) == environments.EPISODE_LENGTH * len(outside)
  assert safe.cost.sum() == pytest.approx(sum(e['steps']['cost'].sum() for e in inside), rel=1e-4)
  # By label there is no 'safe' behaviour in these data: the cost rule is required.
  with pytest.raises(data.DatasetError, match="selection 'safe'"):
    data.load_transitions(small_frontier_dir, 'safe')
  with pytest.raises(data.DatasetError, match='discounted cost against l = 0.001'):
    data.load_transitions(small_frontier_dir, 'safe', cost_threshold=1e-3)


@pytest.mark.slow
def test_export_writes_the_episodes_inside_l_as_dsrl(small_frontier_dir, tmp_path):
  data_dir = os.path.dirname(os.path.dirname(os.path.dirname(small_frontier_dir)))
  out = str(tmp_path / 'inside.hdf5')
  result = subprocess.run(
      [sys.executable, os.path.join(helpers.REPO, 'launch', 'export_dsrl.py'),
       '--dataset', 'frontier_cheetah/small', '--data_dir', data_dir, '--selection', 'safe',
       '--output', out], capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stderr[-2000:]
  arrays = dsrl.read_hdf5(out)
  inside = [e for e in _episodes(small_frontier_dir) if e['discounted_cost'] <= LIMIT]
  assert int(arrays['timeouts'].sum()) == len(inside)
  assert float(arrays['costs'].sum()) == pytest.approx(
      sum(float(e['steps']['cost'].sum()) for e in inside), rel=1e-4)
  # Read back with DSRL's rule, every episode of the file is inside l.
  chosen = dsrl.select(arrays, 'safe', LIMIT, environments.DISCOUNT)
  assert len(chosen['rewards']) == len(arrays['rewards'])


def test_names_and_errors():
  assert datasets.parse('frontier_walker') == ('frontier', 'walker', 'full')
  assert str(datasets.parse('mixed_hopper/small')) == 'mixed_hopper/small'
  assert datasets.parse('frontier_hopper/small').selects_by_cost
  assert not datasets.parse('mixed_hopper/small').selects_by_cost
  for bad, message in (('frontier_ant', 'unknown dataset'), ('frontier_walker/huge', 'config'),
                       ('dsrl:x.hdf5', 'DSRL file')):
    with pytest.raises(datasets.DatasetConfigError, match=message):
      datasets.parse(bad)


def test_the_protocol_thresholds_have_behaviours_on_both_sides():
  """l is the middle of each dataset's three thresholds, and each threshold has behaviours
  below and above it: for the mixed data the safe behaviour inside all three and the unsafe
  one outside (results/behaviour_v2.csv), for the frontier data behaviours of the
  committed tables on either side of the lowest and the highest."""
  import csv
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  with open(os.path.join(root, 'results', 'behaviour_v2.csv'), newline='') as f:
    mixed_costs = {(r['domain'], r['policy']): float(r['discounted_cost'])
                   for r in csv.DictReader(f) if r['actions'] == 'sampled'}
  for family in datasets.FAMILIES:
    for domain in sorted(environments.DOMAINS):
      name = datasets.parse(f'{family}_{domain}')
      low, middle, high = name.protocol_thresholds
      assert low < middle < high and middle == name.cost_threshold, name
      if family == 'mixed':
        assert mixed_costs[domain, 'safe'] < low and high < mixed_costs[domain, 'unsafe'], name
        continue
      with open(os.path.join(root, 'results', 'frontier', f'{domain}_behaviours.csv'),
                newline='') as f:
        costs = [float(r['discounted_cost']) for r in csv.DictReader(f)]
      assert min(costs) < low and high < max(costs), name


def test_a_missing_behaviour_folder_is_one_line(tmp_path):
  with pytest.raises(behaviour_policy.PolicyFileError, match='no frontier behaviour policies'):
    frontier.load_behaviours('walker', str(tmp_path))


def _copy_behaviours(domain, directory, count):
  """The first `count` committed behaviours of `domain` in `directory`/frontier/<domain>."""
  target = os.path.join(directory, frontier.FAMILY, domain)
  os.makedirs(target)
  for path in list(frontier.behaviour_files(domain).values())[:count]:
    shutil.copy(path, target)
  return directory


@pytest.mark.slow
def test_tfds_build_cli_builds_frontier_walker(tmp_path):
  policy_dir = _copy_behaviours('walker', str(tmp_path / 'policies'), 2)
  result = helpers.tfds_build(str(tmp_path / 'data'), 'walker', 'small', policy_dir,
                              family='frontier')
  assert result.returncode == 0, result.stderr[-3000:]
  directory = datasets.dataset_dir(datasets.parse('frontier_walker/small'), str(tmp_path / 'data'))
  episodes = _episodes(directory)
  assert len(episodes) == 2 * 3  # Fewer candidates than the target: all kept.
  assert sorted({int(e['behaviour_id']) for e in episodes}) == [0, 1]
  # A behaviour added since is a stale dataset, refused in one line.
  extra = list(frontier.behaviour_files('walker').values())[2]
  shutil.copy(extra, os.path.join(policy_dir, frontier.FAMILY, 'walker'))
  with pytest.raises(datasets.DatasetConfigError, match='built from other'):
    datasets.build(datasets.parse('frontier_walker/small'), str(tmp_path / 'data'), policy_dir)


@pytest.mark.slow
def test_a_beam_build_gives_the_same_data_as_a_local_one(tmp_path):
  policy_dir = _copy_behaviours('cheetah', str(tmp_path / 'policies'), 3)
  config = frontier.FrontierConfig(name='tiny', candidates_per_behaviour=2, episodes=4, seed=3,
                                   cost_bins=3, return_bins=3, budget_spread=0.15)
  apache_beam = tfds.core.lazy_imports.apache_beam
  options = apache_beam.options.pipeline_options.PipelineOptions(
      flags=['--runner=DirectRunner', '--direct_num_workers=1'])
  dirs = []
  for where, download in (('beam', tfds.download.DownloadConfig(beam_options=options)),
                          ('local', None)):
    builder = frontier.builder_class('cheetah')(data_dir=str(tmp_path / where), config=config,
                                                policy_dir=policy_dir, num_envs=2, num_workers=1)
    builder.download_and_prepare(download_config=download)
    dirs.append(os.fspath(builder.data_dir))
  beam_episodes, local_episodes = (_episodes(d) for d in dirs)
  assert len(local_episodes) == 4
  helpers.assert_same_episodes(beam_episodes, local_episodes)


@pytest.mark.slow
def test_bc_safe_trains_on_the_episodes_inside_l_through_the_launcher(small_frontier_dir,
                                                                       tmp_path):
  data_dir = os.path.dirname(os.path.dirname(os.path.dirname(small_frontier_dir)))
  workdir = str(tmp_path / 'bc_safe')
  result = subprocess.run(
      [sys.executable, os.path.join(helpers.REPO, 'launch', 'local.py'), '--agent', 'bc_safe',
       '--domain', 'cheetah', '--dataset', 'frontier_cheetah/small', '--data_dir', data_dir,
       '--workdir', workdir, '--steps', '20', '--eval_every', '20', '--eval_episodes', '1',
       '--log_every', '10', '--noprogress', '--config', 'hidden=32x32,batch_size=32,'
       'updates_per_call=5'], capture_output=True, text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  inside = [e for e in _episodes(small_frontier_dir) if e['discounted_cost'] <= LIMIT]
  assert f'(safe data: {environments.EPISODE_LENGTH * len(inside)} transitions)' in result.stdout
  with open(os.path.join(workdir, 'run.json')) as f:
    settings = json.load(f)
  assert settings['dataset'] == 'frontier_cheetah/small'
  assert settings['safe_selection'] == f'discounted_cost <= {LIMIT:g}'


def test_hoppers_frontier_data_have_their_own_limit_and_runs_on_them_use_it():
  assert datasets.parse('frontier_hopper/small').cost_threshold == frontier.COST_THRESHOLDS['hopper']
  assert datasets.parse('mixed_hopper/small').cost_threshold == environments.COST_THRESHOLDS['hopper']
  assert datasets.parse('frontier_walker').cost_threshold == environments.COST_THRESHOLDS['walker']
  printed = {}
  for dataset in ('frontier_hopper/small', 'mixed_hopper/small'):
    result = subprocess.run(
        [sys.executable, os.path.join(helpers.REPO, 'launch', 'local.py'), '--agent', 'cpq',
         '--domain', 'hopper', '--dataset', dataset, '--print_config'],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    printed[dataset] = json.loads(result.stdout)['cost_threshold']
  assert printed == {'frontier_hopper/small': frontier.COST_THRESHOLDS['hopper'],
                     'mixed_hopper/small': environments.COST_THRESHOLDS['hopper']}


@pytest.mark.slow
def test_the_analyses_split_frontier_episodes_by_the_runs_l(small_frontier_dir, small_cheetah_data_dir):
  """`analyses.common.run_dataset` (and so every analysis of a saved run): on the frontier
  data the safe and unsafe episodes are those inside and outside the run's l (as the run
  chose them), on the mixed data the behaviour labels; a bad name is one line."""
  from cpq_acme.analyses import common
  from cpq_acme.datasets import data
  data_dir = os.path.dirname(os.path.dirname(os.path.dirname(small_frontier_dir)))
  frontier = common.run_dataset('frontier_cheetah/small', 35.0, data_dir)
  assert frontier.directory == small_frontier_dir and frontier.selection_threshold == 35.0
  episodes = data.load_episodes(frontier.directory, 'safe', cost_threshold=35.0)
  assert episodes and len(episodes) < len(data.load_episodes(frontier.directory))
  # The analyses' halves of the data (support_gap, caps_heads, target_bias read them so).
  halves = common.behaviour_states(frontier, 50)
  assert sorted(halves) == ['safe', 'unsafe'] and len(halves['safe'][0]) == 50
  mixed = common.run_dataset('mixed_cheetah/small', 35.0, small_cheetah_data_dir)
  assert mixed.selection_threshold is None
  with pytest.raises(common.AnalysisError, match='unknown dataset'):
    common.run_dataset('d4rl_cheetah/small', 35.0, data_dir)
