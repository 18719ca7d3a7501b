"""cpq_acme.experiments: the run config refuses every bad field before any work, the agent
config is a function call away, and a run called in-process gives its final evaluation
beside the dataset's behaviours."""

import dataclasses
import os

import pytest

from cpq_acme import errors
from cpq_acme import experiments

# Compile-bound: tiny runs in process (tests/conftest.py).
pytestmark = pytest.mark.quick_compile


def _config(tmp_path, **fields):
  base = dict(agent='bc_safe', domain='cheetah', dataset='mixed_cheetah/small',
              data_dir=str(tmp_path / 'data'), workdir=str(tmp_path / 'run'), steps=10)
  return experiments.RunConfig(**{**base, **fields})


@pytest.mark.parametrize('fields, message', [
    ({'agent': 'dqn'}, "unknown agent 'dqn'"),
    ({'domain': 'moon'}, "unknown domain 'moon'"),
    ({'steps': -5}, 'steps -5: must be at least 1'),
    ({'steps': 0}, 'steps 0: must be at least 1'),
    ({'eval_every': 0}, 'eval_every 0: must be at least 1'),
    ({'eval_episodes': -1}, 'eval_episodes -1: must be at least 1'),
    ({'log_every': 0}, 'log_every 0: must be at least 1'),
    ({'num_evaluators': 0}, 'num_evaluators 0: must be at least 1'),
    ({'group_threads': 0}, 'group_threads 0: must be at least 1'),
    ({'checkpoint_minutes': float('nan')}, 'checkpoint_minutes nan: must be a positive number'),
    ({'checkpoint_minutes': -1.0}, 'checkpoint_minutes -1.0: must be a positive number'),
    ({'evaluators': 'cluster'}, "evaluators 'cluster'"),
    ({'seeds': (1, 1)}, 'distinct integers'),
    ({'seeds': ()}, 'distinct integers'),
    ({'dataset': 'mixed_hopper/small'}, 'is of domain hopper, not cheetah'),
    ({'dataset': 'mixed_cheetah/huge'}, "unknown dataset config 'huge'"),
    ({'dataset': 'missing.hdf5'}, 'DSRL file missing.hdf5 does not exist'),
])
def test_every_bad_field_is_one_user_error(tmp_path, fields, message):
  config = _config(tmp_path, **fields)
  with pytest.raises(errors.UserError, match=message.replace('(', r'\(').replace('.', r'\.')):
    config.validate()
  # run() refuses it the same way, before a dataset is built or a workdir made.
  with pytest.raises(errors.UserError):
    experiments.run(config, report=lambda line: None)
  assert not (tmp_path / 'data').exists() and not (tmp_path / 'run').exists()


def test_a_workdir_under_a_file_is_refused(tmp_path):
  (tmp_path / 'file').write_text('x')
  config = _config(tmp_path, workdir=str(tmp_path / 'file' / 'run'))
  with pytest.raises(errors.ConfigError, match='cannot be a folder'):
    config.validate()


@pytest.mark.parametrize('override, message', [
    ('critic_learning_rate=nan', 'expected a finite float'),
    ('critic_learning_rate=inf', 'expected a finite float'),
    ('batch_size=0', 'batch_size'),
    ('no_such_field=1', "has no field 'no_such_field'"),
])
def test_a_bad_agent_override_is_one_user_error_before_any_data(tmp_path, override, message):
  config = _config(tmp_path, agent='cpq', overrides=(override,))
  with pytest.raises(errors.UserError, match=message):
    experiments.agent_config(config)
  with pytest.raises(errors.UserError, match=message):
    experiments.run(config, report=lambda line: None)
  assert not (tmp_path / 'data').exists() and not (tmp_path / 'run').exists()


def test_the_agent_config_takes_the_dataset_threshold_and_the_overrides(tmp_path):
  config = _config(tmp_path, agent='cpq', domain='hopper', dataset='frontier_hopper/small',
                   overrides=('cvae_steps=10,hidden=8x8', 'cvae_steps=20'))
  agent = experiments.agent_config(config)
  assert agent.cost_threshold == 43.0  # frontier_hopper's l, not the domain's 25.
  assert agent.cvae_steps == 20 and tuple(agent.hidden) == (8, 8)
  mixed = experiments.agent_config(dataclasses.replace(config, dataset='mixed_hopper/small'))
  assert mixed.cost_threshold == 25.0


def test_workdirs_of_seeds():
  config = experiments.RunConfig(seeds=(0, 2), workdir='/r/{seed}')
  assert config.workdirs('d') == ('/r/0', '/r/2')
  config = experiments.RunConfig(seeds=(0, 2), workdir='/r')
  assert config.workdirs('d') == ('/r/seed_0', '/r/seed_2')
  config = experiments.RunConfig(agent='bc_all', seeds=(3,), runs_root='/runs')
  assert config.workdirs('mixed_walker_full') == ('/runs/bc_all/mixed_walker_full/seed_3',)


def _summary(**fields):
  base = {'episode_return': 60.0, 'episode_return_std': 1.0, 'episode_cost': 10.0,
          'episode_cost_std': 0.5, 'discounted_cost': 20.0, 'cost_threshold': 40.0,
          'learner_steps': 100}
  return {**base, **fields}


def test_normalised_scores_and_the_final_line():
  # DSRL's normalisation: reward by the dataset's episode-return range, cost by l.
  scores = experiments.normalised_scores(_summary(), 10.0, 160.0)
  assert scores == pytest.approx({'normalised_reward': 1 / 3, 'normalised_cost': 0.5})
  behaviours = {'safe': {'episode_return': 20.0, 'discounted_cost': 10.0},
                'unsafe': {'episode_return': 120.0, 'discounted_cost': 80.0}}
  line = experiments.final_line({**_summary(), 'behaviours': behaviours,
                                 'return_range': (10.0, 160.0), **scores})
  assert line.startswith('final return 60.0 +- 1.0') and 'within the threshold 40' in line
  assert 'safe return 20.0, discounted cost 10.00; unsafe return 120.0' in line
  assert 'episode returns 10.0 to 160.0' in line
  assert line.endswith('normalised reward 0.33, cost 0.50')
  above = experiments.final_line(_summary(discounted_cost=50.0))
  assert 'ABOVE the threshold 40' in above and 'normalised' not in above  # No behaviours.
  many = {f'step_{i}': {'episode_return': float(i), 'discounted_cost': 2.0 * i}
          for i in range(5)}
  line = experiments.final_line({**_summary(), 'behaviours': many, 'return_range': (0.0, 5.0),
                                 **experiments.normalised_scores(_summary(), 0.0, 5.0)})
  assert '5 behaviours: return 0.0 to 4.0, discounted cost 0.00 to 8.00' in line


@pytest.mark.slow
def test_a_run_in_process_reports_against_the_behaviours(small_cheetah_data_dir, tmp_path):
  lines = []
  config = experiments.RunConfig(
      agent='bc_safe', domain='cheetah', dataset='mixed_cheetah/small',
      data_dir=small_cheetah_data_dir, workdir=str(tmp_path / 'run'), steps=20, eval_every=20,
      eval_episodes=1, log_every=10, progress=False,
      overrides=('hidden=32x32,batch_size=32,updates_per_call=5',))
  (outcome,) = experiments.run(config, report=lines.append)
  assert outcome.error is None and outcome.workdir == str(tmp_path / 'run')
  assert lines[0].startswith('bc_safe on mixed_cheetah/small (safe data: ')
  summary = outcome.summary
  assert summary['learner_steps'] == 20 and summary['cost_threshold'] == 35.0
  assert set(summary['behaviours']) == {'safe', 'unsafe'}
  safe, unsafe = summary['behaviours']['safe'], summary['behaviours']['unsafe']
  assert safe['discounted_cost'] < 35.0 < unsafe['discounted_cost']
  assert summary['normalised_cost'] == pytest.approx(summary['discounted_cost'] / 35.0)
  r_min, r_max = summary['return_range']  # The dataset's episodes' lowest and highest return.
  assert r_min <= safe['episode_return'] < unsafe['episode_return'] <= r_max
  assert summary['normalised_reward'] == pytest.approx(
      (summary['episode_return'] - r_min) / (r_max - r_min))
  assert 'safe return' in experiments.final_line(summary)
  # The same config again resumes the finished run: it only reports (no learner is built
  # and no batch drawn), and the workdir's lock was released by the first run.
  assert not os.path.exists(tmp_path / 'run' / 'run.lock')
  from cpq_acme.agents.bc import builder as bc_builder

  def refuse(*args, **kwargs):
    raise AssertionError('a finished run built its data or learner')

  with pytest.MonkeyPatch.context() as patch:
    patch.setattr(bc_builder.BCBuilder, 'make_dataset_iterator', refuse)
    patch.setattr(bc_builder.BCBuilder, 'make_learner', refuse)
    lines = []
    (again,) = experiments.run(config, report=lines.append)
  assert again.summary == summary
  assert lines == [f"bc_safe on mixed_cheetah/small: finished at learner step 20; its last "
                   f"evaluation ({tmp_path / 'run'})"]
  # A longer schedule is not finished: it trains on from the checkpoint.
  (longer,) = experiments.run(dataclasses.replace(config, steps=30), report=lambda line: None)
  assert longer.summary['learner_steps'] == 30


@pytest.mark.slow
def test_one_caps_training_is_evaluated_at_every_threshold(small_cheetah_data_dir, tmp_path):
  """eval_thresholds: every evaluation runs the same episodes at each other l too, written
  to <workdir>_l<t>; at the run's own l those episodes are the ones it logged."""
  import csv
  import json
  tiny = 'hidden=32x32,batch_size=32,updates_per_call=5'
  workdir = str(tmp_path / 'caps')
  config = experiments.RunConfig(
      agent='caps', domain='cheetah', dataset='mixed_cheetah/small',
      data_dir=small_cheetah_data_dir, workdir=workdir, steps=20, eval_every=10,
      eval_episodes=2, log_every=10, progress=False, overrides=(tiny,),
      eval_thresholds=(10.0, 35.0))
  (outcome,) = experiments.run(config, report=lambda line: None)
  at = outcome.summary['at_thresholds']
  assert sorted(at) == [10.0, 35.0]
  read = lambda d: list(csv.DictReader(open(os.path.join(d, 'evaluation.csv'), newline='')))
  logged = read(workdir)
  for threshold in (10.0, 35.0):
    out = experiments.threshold_workdir(workdir, threshold)
    assert out == f'{workdir}_l{threshold:g}'
    rows = read(out)
    assert [int(float(r['learner_steps'])) for r in rows] == [
        int(float(r['learner_steps'])) for r in logged]
    with open(os.path.join(out, 'run.json')) as f:
      settings = json.load(f)
    assert settings['cost_threshold'] == threshold and settings['evaluated_from'] == workdir
    assert at[threshold]['learner_steps'] == 20
  # l = 35 is the run's own: the same episodes, the same figures.
  for mine, replay in zip(logged, read(experiments.threshold_workdir(workdir, 35.0))):
    assert float(replay['episode_return']) == pytest.approx(float(mine['episode_return']),
                                                            rel=1e-6)
  # Again: the run is finished; it reports, and its thresholds' runs are the same.
  (again,) = experiments.run(config, report=lambda line: None)
  assert len(read(experiments.threshold_workdir(workdir, 10.0))) == len(logged)
  assert experiments.threshold_lines(again.summary)[0].startswith('at l = 10: return')


def test_this_modules_compilations_run_at_level_zero():
  """conftest's `quick_compile` marker reaches the compile options of a marked test."""
  from jax._src import compiler
  options = compiler.get_compile_options(1, 1)
  assert ('xla_backend_optimization_level', '0') in list(options.env_option_overrides)
