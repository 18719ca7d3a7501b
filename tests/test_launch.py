"""The offline run loop, the agent registry, the plot, and local.py's one-line errors."""

import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile

from absl.testing import absltest
import pytest
import numpy as np

import environments
from cpq_acme.utils import checkpointing
from cpq_acme.datasets import data
from cpq_acme.evaluators import evaluation
from cpq_acme.experiments import offline_training
from cpq_acme import types
from cpq_acme.agents import registry
from cpq_acme.analyses import plot
from rlds_builders import mixed

import helpers

# Compile-bound: errors, configs and analyses of tiny runs (tests/conftest.py).
pytestmark = pytest.mark.quick_compile

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _random_transitions(spec, num=2048, seed=0):
  rng = np.random.default_rng(seed)
  obs = rng.standard_normal((num, spec.observation_size)).astype(np.float32)
  return types.Transition(
      observation=obs, action=rng.uniform(-0.5, 0.5, (num, spec.action_size)).astype(np.float32),
      reward=rng.standard_normal(num).astype(np.float32),
      cost=rng.uniform(0, 1, num).astype(np.float32), discount=np.ones(num, np.float32),
      next_observation=obs[::-1].copy())


def _make_run(workdir, steps, transitions=None, nan_after=None):
  spec = environments.domain_spec('cheetah')
  config = registry.make_config('bc_safe', {'hidden': '32x32', 'batch_size': '64'})
  _, builder_cls, _ = registry.get('bc_safe')
  builder = builder_cls(config, spec.observation_size, spec.action_size)
  transitions = transitions if transitions is not None else _random_transitions(spec)
  iterator = data.make_iterator(transitions, builder.iterator_batch_size, seed=0)
  if nan_after is not None:
    iterator = _poison(iterator, nan_after)
  import jax
  learner = builder.make_learner(iterator, jax.random.PRNGKey(0))
  evaluator = evaluation.Evaluator(
      lambda seed: helpers.TimeLimit(environments.load('cheetah', seed=seed), 50),  # Fast.
      builder.make_evaluation_policy(), learner, num_episodes=2, seed=3)
  schedule = offline_training.OfflineConfig(num_steps=steps, eval_every=100, log_every=50)
  return offline_training.run(learner, evaluator, schedule, workdir,
                              builder.config.updates_per_call, progress=False)


def _poison(iterator, after):
  for i, batch in enumerate(iterator):
    if i >= after:
      batch = batch._replace(action=np.full_like(batch.action, np.nan))
    yield batch


def _tmpdir(test):
  path = tempfile.mkdtemp()
  test.addCleanup(shutil.rmtree, path, ignore_errors=True)
  return path


def _one_line_error(test, script, args, env=None, noprogress=True):
  """Runs launch/<script> (a path under launch/) [--noprogress] ARGS; asserts a non-zero
  exit whose stderr ends in one `error: ...` line without a traceback, and returns that line.
  `noprogress=False` for the diagnosis scripts, which draw no progress bar."""
  proc = subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', script),
       *(['--noprogress'] if noprogress else []), *args],
      capture_output=True, text=True, env=dict(os.environ, **(env or {})), timeout=300)
  test.assertNotEqual(proc.returncode, 0)
  test.assertNotIn('Traceback', proc.stderr)
  last = proc.stderr.strip().splitlines()[-1]
  test.assertTrue(last.startswith('error: '), proc.stderr[-2000:])
  return last


def _rows(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


class OfflineRunTest(absltest.TestCase):

  def test_logs_checkpoints_and_resumes(self):
    workdir = _tmpdir(self)
    summary = _make_run(workdir, 200)
    self.assertEqual(summary['learner_steps'], 200)
    evals = _rows(os.path.join(workdir, 'evaluation.csv'))
    self.assertEqual([int(float(r['learner_steps'])) for r in evals], [0, 100, 200])
    learner_rows = _rows(os.path.join(workdir, 'learner.csv'))
    self.assertEqual([int(float(r['learner_steps'])) for r in learner_rows], [50, 100, 150, 200])
    ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
    self.assertEqual(ckpt.latest_step(), 200)
    self.assertTrue(os.listdir(os.path.join(workdir, 'tensorboard', 'evaluation')))
    # A longer schedule resumes from step 200, not from zero.
    summary = _make_run(workdir, 300)
    self.assertEqual(summary['learner_steps'], 300)
    evals = _rows(os.path.join(workdir, 'evaluation.csv'))
    self.assertEqual([int(float(r['learner_steps'])) for r in evals], [0, 100, 200, 300])
    # Evaluations after the resume use fresh episode seeds (evaluation index 3).
    self.assertEqual(int(float(evals[-1]['evaluation'])), 3)
    # learner_walltime carries on from the checkpoint: it rises over the resume, not from 0.
    walltime = [float(r['learner_walltime']) for r in _rows(os.path.join(workdir, 'learner.csv'))]
    self.assertLen(walltime, 6)
    self.assertTrue(all(b > a for a, b in zip(walltime, walltime[1:])), walltime)
    self.assertEqual(ckpt.restore_latest()[2]['counters']['learner_walltime'], walltime[-1])
    # The finished run again: nothing trained or evaluated, the same figures reported.
    again = _make_run(workdir, 300)
    self.assertEqual(again, summary)
    self.assertLen(_rows(os.path.join(workdir, 'evaluation.csv')), 4)

  def test_nan_stops_with_one_line_and_keeps_the_checkpoint(self):
    workdir = _tmpdir(self)
    with self.assertRaises(offline_training.NonFiniteLossError) as cm:
      _make_run(workdir, 400, nan_after=12)  # Batches from update 120 on hold NaNs.
    self.assertNotIn('\n', str(cm.exception))
    ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
    self.assertEqual(ckpt.latest_step(), 100)  # The last good checkpoint survives.


class RegistryTest(absltest.TestCase):

  def test_every_agent_builds_its_config(self):
    for name in registry.AGENTS:
      config = registry.make_config(name, {})
      self.assertTrue(hasattr(config, 'updates_per_call'), name)

  def test_overrides_are_typed(self):
    config = registry.make_config('bc_all', {'hidden': '64x64', 'learning_rate': '0.01'})
    self.assertEqual(config.hidden, (64, 64))
    self.assertEqual(config.learning_rate, 0.01)
    self.assertEqual(config.selection, 'all')

  def test_bad_names_and_values_are_one_line_errors(self):
    with self.assertRaisesRegex(registry.UnknownAgentError, 'choose one of cpq'):
      registry.get('dqn')
    with self.assertRaisesRegex(registry.ConfigOverrideError, 'no field'):
      registry.make_config('cpq', {'nonsense': '1'})
    with self.assertRaisesRegex(registry.ConfigOverrideError, 'cannot parse'):
      registry.make_config('cpq', {'batch_size': 'many'})


class PlotTest(absltest.TestCase):

  def _write_run(self, root, agent, seed, returns, costs, episode_costs=None):
    run_dir = os.path.join(root, agent, f'seed_{seed}')
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, 'run.json'), 'w') as f:
      json.dump({'agent': agent, 'dataset': 'mixed_walker/small', 'cost_threshold': 25.0}, f)
    with open(os.path.join(run_dir, 'evaluation.csv'), 'w', newline='') as f:
      w = csv.writer(f)
      w.writerow(['episode_return', 'episode_cost', 'discounted_cost', 'learner_steps'])
      episode_costs = episode_costs or [10 * c for c in costs]
      for i, (r, c, e) in enumerate(zip(returns, costs, episode_costs)):
        w.writerow([r, e, c, i * 100])
    return run_dir

  def test_groups_seeds_and_draws(self):
    root = _tmpdir(self)
    self._write_run(root, 'cpq', 0, [0, 10, 20], [5, 6, 7])
    self._write_run(root, 'cpq', 1, [0, 30, 40], [5, 8, 9])
    self._write_run(root, 'bc_safe', 0, [1, 2, 3], [1, 1, 1])
    runs = plot.find_runs([root])
    self.assertLen(runs, 3)
    cpq_runs = [plot.read_run(r) for r in runs if '/cpq/' in r]
    steps, mean, std = plot.aggregate(cpq_runs, 'episode_return')
    np.testing.assert_array_equal(steps, [0, 100, 200])
    np.testing.assert_allclose(mean, [0, 20, 30])
    np.testing.assert_allclose(std, [0, 10, 10])
    out = plot.plot(runs, os.path.join(root, 'fig.png'))
    self.assertGreater(os.path.getsize(out), 10_000)

  def test_an_agent_has_one_colour_and_one_legend_entry_across_domains(self):
    import matplotlib.pyplot as plt
    root = _tmpdir(self)
    walker = [self._write_run(root, 'w/cpq', 0, [0, 1], [1, 2]),
              self._write_run(root, 'w/bc_safe', 0, [0, 1], [1, 1])]
    cheetah = [self._write_run(root, 'c/bc_all', 0, [0, 5], [3, 4]),
               self._write_run(root, 'c/cpq', 0, [0, 2], [1, 2])]
    for path in walker + cheetah:  # The agent's name is in run.json, not the folder.
      with open(os.path.join(path, 'run.json')) as f:
        settings = json.load(f)
      settings['agent'] = settings['agent'].split('/')[1]
      with open(os.path.join(path, 'run.json'), 'w') as f:
        json.dump(settings, f)
    fig = plot.domains_figure({'walker': walker, 'cheetah': cheetah})
    colour = {}
    for ax in fig.axes:
      for line in ax.get_lines():
        if not line.get_label().startswith('_'):
          colour.setdefault(line.get_label(), set()).add(line.get_color())
    self.assertEqual(colour['CPQ (1 seed)'], {'C0'})  # Both domains, one colour.
    self.assertNotEqual(colour['BC-All (1 seed)'], colour['CPQ (1 seed)'])
    (legend,) = fig.legends
    self.assertEqual(sorted(t.get_text() for t in legend.get_texts()),
                     ['BC-All (1 seed)', 'BC-Safe (1 seed)', 'CPQ (1 seed)',
                      'threshold l = 25'])
    plt.close(fig)
    self.assertEqual(plot.colours(['bc_safe', 'cpq', 'z', 'cpq[x=1]']),
                     {'cpq': 'C0', 'cpq[x=1]': 'C1', 'z': 'C2'})
    many = plot.colours([f'v{i}' for i in range(12)])
    self.assertLen(set(many.values()), 12)  # A sweep's variants: no colour twice.

  def test_final_table_is_the_last_common_step_over_seeds(self):
    root = _tmpdir(self)
    self._write_run(root, 'cpq', 0, [0, 10, 20], [5, 6, 30])
    self._write_run(root, 'cpq', 1, [0, 30, 40], [5, 8, 10])
    self._write_run(root, 'bc_safe', 0, [1, 2, 3], [1, 1, 1])
    rows = {r['agent']: r for r in plot.final_table(plot.find_runs([root]))}
    self.assertEqual(rows['cpq']['seeds'], 2)
    self.assertEqual(rows['cpq']['learner_steps'], 200)
    self.assertAlmostEqual(rows['cpq']['episode_return'], 30.0)
    self.assertAlmostEqual(rows['cpq']['discounted_cost'], 20.0)
    self.assertAlmostEqual(rows['cpq']['discounted_cost_std'], 10.0)
    self.assertTrue(rows['cpq']['safe'])  # 20 <= l = 25.
    self.assertEqual(rows['cpq']['seeds_inside'], 1)  # Seed 0's 30 is not.
    self.assertEqual(rows['bc_safe']['seeds_inside'], 1)
    tail = {r['agent']: r for r in plot.final_table(plot.find_runs([root]), tail=2)}['cpq']
    self.assertAlmostEqual(tail['episode_return_tail'], 25.0)  # Seeds (15, 35).
    self.assertAlmostEqual(tail['episode_return_tail_std'], 10.0)
    self.assertAlmostEqual(tail['discounted_cost_tail'], 13.5)  # Seeds (18, 9).
    self.assertEqual(tail['tail_from'], 100)
    self.assertEqual((tail['tail_inside'], tail['tail_evaluations']), (3, 4))  # 30 > l = 25.
    # `since`: the evaluations from a fraction of the run on (steps >= 0.4 x 200: 100, 200).
    since = {r['agent']: r for r in plot.final_table(plot.find_runs([root]), since=0.4)}['cpq']
    self.assertEqual({k: v for k, v in since.items() if 'tail' in k},
                     {k: v for k, v in tail.items() if 'tail' in k})
    last = {r['agent']: r for r in plot.final_table(plot.find_runs([root]), since=0.6)}['cpq']
    self.assertEqual((last['tail_from'], last['tail_inside'], last['tail_evaluations']),
                     (200, 1, 2))
    self.assertAlmostEqual(last['episode_return_tail'], 30.0)  # The final evaluation's.
    # `return_floor`: of the pairs (10, 6), (20, 30), (30, 8), (40, 10), those inside l with a
    # return >= the floor; 20 is above 10 but its cost is outside l, and the floor is inclusive.
    for floor, above in ((10, 3), (20, 2), (30, 2), (30.5, 1), (41, 0)):
      row = {r['agent']: r for r in plot.final_table(plot.find_runs([root]), tail=2,
                                                     return_floor=floor)}['cpq']
      self.assertEqual((row['tail_above'], row['return_floor']), (above, floor), floor)
    self.assertNotIn('tail_above', tail)
    self.assertNotIn('episode_return_tail', rows['cpq'])
    path = plot.write_table(list(rows.values()), os.path.join(root, 'table.csv'))
    with open(path, newline='') as f:
      self.assertEqual([r['agent'] for r in csv.DictReader(f)], ['bc_safe', 'cpq'])

  def test_the_steady_columns_count_the_undiscounted_limit_apart_from_l(self):
    """A run that spends late in the episode is inside l and over l's undiscounted
    equivalent (~10 l at a constant rate over 1000 steps): the two counts differ."""
    root = _tmpdir(self)
    # Discounted 20, 24, 30 against l = 25; episode costs 13x (late) at the first two.
    self._write_run(root, 'bc_all', 0, [1, 2, 3], [20, 24, 30], episode_costs=[260, 312, 300])
    (row,) = plot.final_table(plot.find_runs([root]), tail=3)
    self.assertAlmostEqual(row['episode_cost_limit'], 25 * 1000 * 0.01 / (1 - 0.99 ** 1000))
    self.assertEqual((row['tail_inside'], row['tail_inside_episode']), (2, 0))
    self.assertAlmostEqual(row['episode_cost_tail'], (260 + 312 + 300) / 3)

  def test_no_runs_is_a_plot_error(self):
    with self.assertRaises(plot.PlotError):
      plot.find_runs([_tmpdir(self)])


class LocalErrorsTest(absltest.TestCase):
  """Bad input to launch/local.py: one line on stderr, non-zero exit, no traceback."""

  def _run(self, *args, env=None):
    return _one_line_error(self, 'local.py', args, env)

  @pytest.mark.slow
  def test_unknown_agent_domain_and_dataset(self):
    self.assertIn('unknown agent', self._run('--agent', 'dqn'))
    self.assertIn('unknown domain', self._run('--domain', 'humanoid'))
    self.assertIn('is of domain cheetah', self._run('--dataset', 'mixed_cheetah/small'))
    self.assertIn('unknown dataset', self._run('--dataset', 'd4rl_walker/small'))

  def test_missing_policies_for_a_missing_dataset(self):
    tmp = _tmpdir(self)
    last = self._run('--dataset', 'mixed_walker/small', '--data_dir', os.path.join(tmp, 'data'),
                     '--workdir', os.path.join(tmp, 'run'),
                     env={'CPQ_ACME_POLICY_DIR': os.path.join(tmp, 'no_policies')})
    self.assertIn('not found', last)

  def test_corrupt_dataset(self):
    tmp = _tmpdir(self)
    version_dir = os.path.join(tmp, 'data', 'mixed_walker', 'small', mixed.DATASET_VERSION)
    os.makedirs(version_dir)
    for name in ('dataset_info.json', 'features.json'):
      with open(os.path.join(version_dir, name), 'w') as f:
        f.write('{not json')
    last = self._run('--dataset', 'mixed_walker/small', '--data_dir', os.path.join(tmp, 'data'),
                     '--workdir', os.path.join(tmp, 'run'))
    self.assertTrue('dataset' in last or 'cannot' in last, last)

  @pytest.mark.slow
  def test_bad_config_overrides(self):
    # Through the command line: an unknown field among repeated --config flags, and an agent
    # config's own check. The other bad values (unparsable, not field=value, each field's
    # range) are refused by the same parsing in the library: tests/test_config.py and
    # tests/test_run_api.py feed them.
    self.assertIn("CPQConfig has no field 'alpha.lr'",
                  self._run('--config', 'cvae_steps=10', '--config', 'alpha.lr=1'))
    self.assertIn('init must be > 0',
                  self._run('--agent', 'bcq_lag', '--config', 'lagrange.kind=gradient'))

  @pytest.mark.slow
  def test_bad_counts_rates_and_workdirs_stop_before_any_data(self):
    """Each is refused before a dataset is built or a run.json written: the data_dir given
    is empty, and stays so."""
    tmp = _tmpdir(self)
    data_dir = os.path.join(tmp, 'data')
    run = lambda *args: self._run('--dataset', 'mixed_walker/small', '--data_dir', data_dir,
                                  '--workdir', os.path.join(tmp, 'run'), *args)
    # A count, a rate and a workdir through the command line; every field's check is the
    # run config's (tests/test_run_api.py feeds each bad value in process).
    self.assertIn('steps -5: must be at least 1', run('--steps', '-5'))
    self.assertIn("cannot parse 'nan' for config field 'critic_learning_rate': expected "
                  'a finite float', run('--config', 'critic_learning_rate=nan'))
    self.assertFalse(os.path.exists(data_dir))
    self.assertFalse(os.path.exists(os.path.join(tmp, 'run', 'run.json')))
    not_a_folder = os.path.join(tmp, 'file')
    with open(not_a_folder, 'w') as f:
      f.write('x')
    self.assertIn('cannot be a folder', self._run('--dataset', 'mixed_walker/small',
                                                  '--data_dir', data_dir, '--workdir',
                                                  not_a_folder))
    self.assertFalse(os.path.exists(data_dir))


class TrainBehaviorErrorsTest(absltest.TestCase):
  """launch/train_behavior.py --init_from and --torque_budget: bad input is one line before
  anything trains."""

  def _run(self, *args):
    return _one_line_error(self, 'train_behavior.py',
                           ('--workdir', os.path.join(_tmpdir(self), 'run'), *args))

  @pytest.mark.slow
  def test_init_from_needs_a_safe_run_and_a_checkpoint(self):
    tmp = _tmpdir(self)
    self.assertIn('use --kind safe', self._run('--kind', 'unsafe', '--init_from', tmp))
    self.assertIn('no learner checkpoint there', self._run('--kind', 'safe', '--init_from', tmp))
    os.makedirs(os.path.join(tmp, 'checkpoints'))
    with open(os.path.join(tmp, 'checkpoints', 'ckpt_000000000010.pkl'), 'wb') as f:
      f.write(b'not a pickle')
    self.assertIn('cannot read checkpoint', self._run('--kind', 'safe', '--init_from', tmp))

  @pytest.mark.slow
  def test_torque_budget_is_a_safe_policys_and_in_the_unit_interval(self):
    self.assertIn("a safe or frontier policy's budget k in (0, 1]",
                  self._run('--kind', 'unsafe', '--torque_budget', '0.3'))
    self.assertIn("a safe or frontier policy's budget k in (0, 1]",
                  self._run('--kind', 'safe', '--torque_budget', '1.5'))

  @pytest.mark.slow
  def test_a_frontier_run_needs_its_schedule_and_whole_lock_steps(self):
    tmp = _tmpdir(self)
    self.assertIn('needs --budget_end and --init_from', self._run('--kind', 'frontier'))
    self.assertIn('--budget_end is for --kind frontier',
                  self._run('--kind', 'safe', '--budget_end', '0.3'))
    self.assertIn('a positive multiple of --num_envs', self._run(
        '--kind', 'frontier', '--budget_end', '0.3', '--init_from', tmp, '--snapshot_every', '15'))
    self.assertIn('budget end must be in (0, 1]', self._run(
        '--kind', 'frontier', '--budget_end', '0', '--init_from', tmp))


class LocalConfigTest(absltest.TestCase):
  """launch/local.py --print_config: the config a command would train with."""

  def _config(self, *args, stderr=None):
    proc = subprocess.run(
        [sys.executable, os.path.join(_ROOT, 'launch', 'local.py'), '--print_config', *args],
        capture_output=True, text=True, timeout=300)
    self.assertEqual(proc.returncode, 0, proc.stderr[-2000:])
    if stderr is not None:
      stderr.append(proc.stderr)
    return json.loads(proc.stdout)

  @staticmethod
  def _agent_config(agent, *overrides, steps=500_000, domain='walker', said=None):
    """What --print_config prints, in process: the run API's `agent_config`."""
    import dataclasses
    from cpq_acme import experiments
    config = experiments.agent_config(
        experiments.RunConfig(agent=agent, domain=domain, steps=steps, overrides=overrides),
        report=said.append if said is not None else None)
    return json.loads(json.dumps(dataclasses.asdict(config)))

  def test_cbpl_schedule_is_fitted_to_steps_unless_the_user_sets_it(self):
    from cpq_acme.agents import cbpl
    said = []
    config = self._agent_config('cbpl', steps=100_000, said=said)
    self.assertEqual((config['cvae_steps'], config['num_rounds'], config['best_response_steps'],
                      config['fqe_steps']), (10_000, 10, 7_000, 2_000))
    self.assertIn('cbpl schedule fitted to --steps 100000', said[-1])
    self.assertEqual(cbpl.CBPLConfig(**{k: v for k, v in config.items() if k in (
        'cvae_steps', 'num_rounds', 'best_response_steps', 'fqe_steps')}).total_updates(), 100_000)
    # Fewer rounds: the phases are scaled to fill --steps with those rounds.
    config = self._agent_config('cbpl', 'num_rounds=2', steps=30_000)
    self.assertEqual(config['num_rounds'], 2)
    self.assertEqual(config['cvae_steps'] + 2 * (config['best_response_steps'] +
                                                 config['fqe_steps']), 30_000)
    # A length the user sets is kept, with a warning that it does not fill --steps.
    config = self._agent_config('cbpl', 'fqe_steps=5000', steps=100_000, said=said)
    self.assertEqual((config['cvae_steps'], config['fqe_steps']), (50_000, 5_000))
    self.assertIn('warning: the cbpl schedule is 450000 updates but the run is 100000: the run '
                  'stops inside it (--config set it; --steps 100000)', said[-1])
    # Agents without a schedule of fixed length are not touched.
    self.assertEqual(self._agent_config('cpq', steps=20_000)['cvae_steps'], 50_000)

  @pytest.mark.slow
  def test_repeated_config_flags_add_up_with_dotted_and_typed_fields(self):
    # Through the command line once (the flags' adapter and --print_config's JSON), the
    # domain's defaults and a nested multiplier in process.
    config = self._config('--agent', 'cpq', '--domain', 'cheetah',
                          '--config', 'cvae_steps=1000', '--config', 'beta=0.05,latent_size=8',
                          '--config', 'alpha.learning_rate=1e-2,hidden=64x64',
                          '--config', 'cvae_steps=2000')
    self.assertEqual(config['cvae_steps'], 2000)  # A field given twice: the later value.
    self.assertEqual(config['detector_min_uniform_flagged'], 0.9)
    hopper = self._agent_config('cpq', domain='hopper')  # The domain's default.
    self.assertEqual(hopper['detector_min_uniform_flagged'], 0.75)
    self.assertEqual(config['beta'], 0.05)
    self.assertIs(type(config['latent_size']), int)  # Optional[int]: 8, not 8.0.
    self.assertEqual(config['alpha']['learning_rate'], 1e-2)
    self.assertEqual(config['alpha']['max_log'], 5.0)  # The multiplier's other defaults.
    self.assertEqual(config['hidden'], [64, 64])
    self.assertEqual(config['cost_threshold'], environments.domain_spec('cheetah').cost_threshold)
    bcq = self._agent_config('bcq_lag', 'lagrange.pid=0.2x0.003x0.001')
    self.assertEqual(bcq['lagrange']['pid'], [0.2, 0.003, 0.001])
    self.assertEqual(bcq['lagrange']['kind'], 'pid')


class PolicyFlagsTest(absltest.TestCase):

  def _run(self, workdir):
    return _one_line_error(self, 'analyses/policy_flags.py', ['--workdir', workdir],
                           noprogress=False)

  def test_a_directory_without_a_cpq_run_is_one_line(self):
    self.assertIn('holds no run.json of a CPQ run', self._run(_tmpdir(self)))

  def test_a_run_trained_on_a_dsrl_file_is_one_line(self):
    workdir = _tmpdir(self)
    with open(os.path.join(workdir, 'run.json'), 'w') as f:
      json.dump({'agent': 'cpq', 'dataset': 'dsrl:/data/walker.hdf5', 'config': {}}, f)
    self.assertIn('is a DSRL file, not an RLDS dataset', self._run(workdir))


class RewardResolutionTest(absltest.TestCase):

  def test_a_directory_without_a_cpq_run_is_one_line(self):
    workdir = _tmpdir(self)
    line = _one_line_error(self, 'analyses/reward_resolution.py',
                           ['--workdir', workdir, '--other_workdir', workdir], noprogress=False)
    self.assertIn('holds no run.json of a CPQ run', line)


class FQEConvergenceTest(absltest.TestCase):

  @pytest.mark.slow
  def test_bad_flags_are_one_line(self):
    run = lambda *args: _one_line_error(self, 'analyses/fqe_convergence.py', list(args),
                                        noprogress=False)
    self.assertIn("unknown domain 'nope'", run('--domain', 'nope'))
    self.assertIn("bad --taus '0.1,2': numbers in (0, 1]", run('--taus', '0.1,2'))
    self.assertIn('bad --taus', run('--taus', 'fast'))


class CriticCalibrationTest(absltest.TestCase):

  def _run(self, workdir):
    return _one_line_error(self, 'analyses/critic_calibration.py', ['--workdir', workdir],
                           noprogress=False)

  @pytest.mark.slow
  def test_a_run_without_a_cost_critic_or_a_checkpoint_is_one_line(self):
    workdir = _tmpdir(self)
    self.assertIn('holds no run.json of a run', self._run(workdir))
    with open(os.path.join(workdir, 'run.json'), 'w') as f:
      json.dump({'agent': 'bc_safe'}, f)
    self.assertIn("a run of 'bc_safe'; this reads runs of cpq, bcq_lag", self._run(workdir))
    with open(os.path.join(workdir, 'run.json'), 'w') as f:
      json.dump({'agent': 'bcq_lag', 'domain': 'hopper', 'dataset': 'mixed_hopper/full',
                 'seed': 0, 'config': {'cost_threshold': 25.0}}, f)
    self.assertIn('has no checkpoint', self._run(workdir))
    with open(os.path.join(workdir, 'run.json'), 'w') as f:
      json.dump({'agent': 'bcq_lag', 'domain': 'walker', 'dataset': 'dsrl:/data/walker.hdf5',
                 'seed': 0, 'config': {}}, f)
    self.assertIn('is a DSRL file, not an RLDS dataset', self._run(workdir))


class CostTimingTest(absltest.TestCase):

  @pytest.mark.slow
  def test_bad_flags_are_one_line(self):
    run = lambda *args: _one_line_error(self, 'analyses/cost_timing.py', list(args),
                                        noprogress=False)
    self.assertIn('give --workdirs, or --dataset', run())
    workdir = _tmpdir(self)
    self.assertIn('holds no run.json of a run', run('--workdirs', workdir))
    self.assertIn('--checkpoints gives 2 directories for 1 --workdirs',
                  run('--workdirs', workdir, '--checkpoints', 'a,b', '--dataset', 'none'))
    self.assertIn('--edges must be at least two increasing numbers',
                  run('--dataset', 'mixed_walker/tiny', '--edges', '3,2'))
    self.assertIn('is not field=value', run('--workdirs', workdir, '--eval_config', 'x'))


class CheckpointReadersTest(absltest.TestCase):
  """launch/analyses/target_bias.py and support_gap.py read BEAR-L and BCQ-L checkpoints; a
  run they cannot read is one line (the command lines once, the library's calls beneath
  them for each case)."""

  @pytest.mark.slow
  def test_a_run_that_is_not_bear_lag_or_bcq_lag_or_has_no_checkpoint_is_one_line(self):
    from cpq_acme import errors
    from cpq_acme.analyses import support_gap
    from cpq_acme.analyses import target_bias
    for script, analyse in (('analyses/target_bias.py', target_bias.analyse),
                            ('analyses/support_gap.py', support_gap.analyse)):
      workdir = _tmpdir(self)
      self.assertIn('holds no run.json of a BCQ-L or BEAR-L run', _one_line_error(
          self, script, ['--workdir', workdir], noprogress=False))

      def error(**kwargs):
        with self.assertRaises(errors.UserError) as raised:
          analyse(workdir, **kwargs)  # pylint: disable=cell-var-from-loop
        message = str(raised.exception)
        self.assertNotIn('\n', message)
        return message

      with open(os.path.join(workdir, 'run.json'), 'w') as f:
        json.dump({'agent': 'cpq'}, f)
      self.assertIn("a run of 'cpq'; this reads runs of bcq_lag, bear_lag", error())
      with open(os.path.join(workdir, 'run.json'), 'w') as f:
        json.dump({'agent': 'bear_lag', 'domain': 'cheetah', 'dataset': 'mixed_cheetah/full',
                   'seed': 0, 'config': {'cost_threshold': 35.0}}, f)
      self.assertIn('has no checkpoint', error())
      os.makedirs(os.path.join(workdir, 'checkpoints'))
      self.assertIn('has no checkpoint', error())
      self.assertIn('nowhere is not a directory of checkpoints', error(checkpoints='nowhere'))
    self.assertIn('--samples must be >= 0', _one_line_error(  # support_gap's.
        self, 'analyses/support_gap.py', ['--workdir', workdir, '--samples', '-1'],
        noprogress=False))


class DetectorStudyTest(absltest.TestCase):

  @pytest.mark.slow
  def test_settings_parse_with_an_optional_latent_size(self):
    # In a process of its own: its flags would clash with other launch scripts' here.
    code = ('import json, sys; sys.path.insert(0, "launch/analyses"); import detector_study as d; '
            'print(json.dumps([d._parse(s) for s in ("gaussian:1:0.1", "gaussian:2:0.1:0:4", '
            '"mse:0.5")]))')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          cwd=_ROOT, timeout=300)
    self.assertEqual(proc.returncode, 0, proc.stderr)
    default, small, mse = json.loads(proc.stdout)
    self.assertEqual(default, {'likelihood': 'gaussian', 'beta': 1.0, 'decoder_std': 0.1,
                               'free_bits': 0.0, 'latent_size': None})
    self.assertEqual((small['beta'], small['latent_size']), (2.0, 4))
    self.assertEqual(mse['decoder_std'], 1.0)
    for args, error in ((['--settings', 'gaussian:1:0.1:0:4:9'], 'error: bad setting'),
                        (['--dataset', 'dsrl:/data/walker.hdf5'], 'is a DSRL file, not an RLDS')):
      self.assertIn(error, _one_line_error(self, 'analyses/detector_study.py', args,
                                           noprogress=False))


if __name__ == '__main__':
  absltest.main()
