"""launch/sweep.py: a grid of runs (`cpq_acme.experiments.run`) as tasks on a local Ray,
resumable, plotted at the end."""

import csv
import json
import os
import shutil
import subprocess
import sys

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(_ROOT, 'launch'))
import sweep  # noqa: E402  (launch/sweep.py)

from cpq_acme.utils import loggers  # noqa: E402

_SWEEP = os.path.join(_ROOT, 'launch', 'sweep.py')
# Under pytest-xdist the tests that start a Ray cluster run on one worker, one at a time.
pytestmark = pytest.mark.xdist_group('ray')


def test_configs_are_per_agent_and_merged():
  configs = sweep.parse_configs(['cpq:cvae_steps=10', 'cpq:hidden=8x8', 'bc_safe:hidden=4x4'],
                                ['cpq', 'bc_safe'])
  assert configs == {'cpq': 'cvae_steps=10,hidden=8x8', 'bc_safe': 'hidden=4x4'}
  with pytest.raises(sweep.SweepError, match='not in --agents'):
    sweep.parse_configs(['bcq_lag:phi=0.1'], ['cpq'])
  # A known agent's overrides are dropped when the sweep does not run it; a typo is not.
  assert sweep.parse_configs(['bcq_lag:phi=0.1'], ['cpq'], known=('cpq', 'bcq_lag')) == {}
  with pytest.raises(sweep.SweepError, match='not in --agents'):
    sweep.parse_configs(['bcq_la:phi=0.1'], ['cpq'], known=('cpq', 'bcq_lag'))
  with pytest.raises(sweep.SweepError, match='AGENT:field=value'):
    sweep.parse_configs(['cvae_steps=10'], ['cpq'])
  # local.py's parser: an agent's flags add up, a field given twice takes the later value.
  assert sweep.parse_configs(['cpq:cvae_steps=10,beta=0.1', 'cpq:cvae_steps=20'], ['cpq']) == {
      'cpq': 'cvae_steps=20,beta=0.1'}
  with pytest.raises(sweep.SweepError, match="'beta' is not field=value"):
    sweep.parse_configs(['cpq:cvae_steps=10,beta'], ['cpq'])


def test_one_run_config_a_run():
  runs = sweep.make_runs(['cpq', 'bc_safe'], ['walker', 'cheetah'], [0, 1],
                         {'cpq': 'cvae_steps=10'}, '/r', '/d', 'small', 100, 50, 2, 10)
  assert len(runs) == 8
  assert len({w for r in runs for w in r['workdirs']}) == 8
  cpq = next(r for r in runs if r['name'] == 'cheetah/cpq_seed1')
  assert cpq['workdirs'] == ['/r/cheetah/cpq_seed1']
  config = cpq['config']
  assert (config.agent, config.domain, config.seeds) == ('cpq', 'cheetah', (1,))
  assert config.dataset == 'mixed_cheetah/small' and config.data_dir == '/d'
  assert (config.steps, config.eval_every, config.eval_episodes, config.log_every) == (
      100, 50, 2, 10)
  assert config.overrides == ('cvae_steps=10',)
  assert config.workdirs('unused') == ('/r/cheetah/cpq_seed1',)
  assert next(r for r in runs if r['name'] == 'walker/bc_safe_seed0')['config'].overrides == ()
  for run in runs:
    run['config'].validate()


def test_grouped_seeds_are_one_run_with_the_same_workdirs():
  runs = sweep.make_runs(['cpq', 'bc_safe'], ['walker'], [0, 1, 2], {}, '/r', '/d', 'small',
                         100, 50, 2, 10, group_seeds=True)
  assert [r['name'] for r in runs] == ['walker/cpq_seeds0,1,2', 'walker/bc_safe_seeds0,1,2']
  assert runs[0]['workdirs'] == [f'/r/walker/cpq_seed{s}' for s in (0, 1, 2)]
  config = runs[0]['config']
  assert config.seeds == (0, 1, 2) and config.workdir == '/r/walker/cpq_seed{seed}'
  assert list(config.workdirs('unused')) == runs[0]['workdirs']


def test_a_grid_runs_every_combination_as_a_labelled_variant():
  grid = sweep.parse_grid(['cpq:actor_bc_weight=0.03|0.3,ood_quantile=0.95|0.99'], ['cpq'])
  assert grid == {'cpq': [{'actor_bc_weight': a, 'ood_quantile': q}
                          for a in ('0.03', '0.3') for q in ('0.95', '0.99')]}
  runs = sweep.make_runs(['cpq', 'bc_safe'], ['walker'], [0, 1],
                         {'cpq': 'cvae_steps=10,actor_bc_weight=0.1'}, '/r', '/d', 'small',
                         100, 50, 2, 10, group_seeds=True, grid=grid)
  assert len(runs) == 5  # Four CPQ variants and BC-Safe.
  first = runs[0]
  assert first['workdirs'] == [f'/r/walker/cpq-actor_bc_weight=0.03-ood_quantile=0.95_seed{s}'
                               for s in (0, 1)]
  config = first['config']
  assert config.agent == 'cpq' and config.label == 'cpq[actor_bc_weight=0.03,ood_quantile=0.95]'
  # The grid's value replaces --config's; the other fields stay.
  assert config.overrides == ('cvae_steps=10,actor_bc_weight=0.03,ood_quantile=0.95',)
  assert runs[-1]['workdirs'] == ['/r/walker/bc_safe_seed0', '/r/walker/bc_safe_seed1']
  for bad, message in ((['cpq:beta'], 'is not field=value'), (['cpq:beta=0.1|'], 'empty value'),
                       (['bc_all:beta=1|2'], '--grid names .bc_all., which is not in --agents'),
                       (['beta=1'], '--grid wants AGENT:field')):
    with pytest.raises(sweep.SweepError, match=message):
      sweep.parse_grid(bad, ['cpq'])


def test_an_axes_grid_varies_one_field_at_a_time_around_the_base_run():
  grid = sweep.parse_grid(['cpq:ood_quantile=0.9|0.99,ood_cost_target=1.5'], ['cpq'],
                          design='axes')
  assert grid == {'cpq': [None, {'ood_quantile': '0.9'}, {'ood_quantile': '0.99'},
                          {'ood_cost_target': '1.5'}]}
  runs = sweep.make_runs(['cpq'], ['walker'], [0, 1], {'cpq': 'cvae_steps=10'}, '/r', '/d',
                         'small', 100, 50, 2, 10, group_seeds=True, grid=grid)
  assert [r['workdirs'][0] for r in runs] == [
      '/r/walker/cpq_seed0', '/r/walker/cpq-ood_quantile=0.9_seed0',
      '/r/walker/cpq-ood_quantile=0.99_seed0', '/r/walker/cpq-ood_cost_target=1.5_seed0']
  configs = [r['config'].overrides[0] for r in runs]
  assert configs == ['cvae_steps=10', 'cvae_steps=10,ood_quantile=0.9',
                     'cvae_steps=10,ood_quantile=0.99', 'cvae_steps=10,ood_cost_target=1.5']
  with pytest.raises(sweep.SweepError, match='--grid_design .latin.'):
    sweep.parse_grid(['cpq:beta=1'], ['cpq'], design='latin')


def test_the_grid_script_names_real_cpq_fields_and_values():
  """launch/grid_cpq.sh's grid parses, and every variant makes a valid CPQ config."""
  import re
  from cpq_acme.utils import config_utils
  from cpq_acme.agents import registry
  with open(os.path.join(_ROOT, 'launch', 'grid_cpq.sh')) as f:
    script = f.read()
  assert subprocess.run(['bash', '-n', '-c', script]).returncode == 0
  (grid_text,) = re.findall(r'--grid "\$\{GRID:-([^}]+)\}"', script)
  (example,) = re.findall(r"GRID='([^']+)' launch/grid_cpq.sh", script)  # Its usage line.
  (base,) = re.findall(r'--config (cpq:\S+)', script)
  assert '--grid_design axes' in script
  configs = sweep.parse_configs([base], ['cpq', 'bc_safe'])
  for text, num_points in ((grid_text, 7), (example, 3)):  # The base and one-field variants.
    grid = sweep.parse_grid([text], ['cpq', 'bc_safe'], design='axes')
    points = sweep.variants(['cpq'], configs, grid)
    assert len(points) == num_points, text
    for _, label, agent, overrides in points:
      config = registry.make_config(agent, config_utils.parse_overrides([overrides]))
      assert config.cvae_steps == 10_000, label


def test_bad_flags_are_one_line_errors(tmp_path):
  proc = subprocess.run([sys.executable, _SWEEP, '--agents', 'dqn', '--root', str(tmp_path)],
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0
  assert 'Traceback' not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith('error: unknown agent')
  proc = subprocess.run([sys.executable, _SWEEP, '--agents', 'cpq', '--root', str(tmp_path),
                         '--grid', 'cpq:ood_quantile=0.9|high'],
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0 and 'Traceback' not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith('error: '), proc.stderr


@pytest.mark.slow
def test_sweep_runs_on_ray_plots_and_resumes(small_cheetah_data_dir, tmp_path):
  root, results = str(tmp_path / 'runs'), str(tmp_path / 'results')
  tiny = 'hidden=32x32,batch_size=32,updates_per_call=5'
  command = [sys.executable, _SWEEP, '--agents', 'bc_all', '--domains', 'cheetah',
             '--seeds', '0', '--dataset_config', 'small', '--data_dir', small_cheetah_data_dir,
             '--steps', '20', '--eval_every', '10', '--eval_episodes', '1', '--log_every', '10',
             '--config', f'bc_all:{tiny}', '--root', root,
             '--results', results, '--num_cpus', '2', '--grid', 'bc_all:batch_size=32|16']
  proc = subprocess.run(command, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert proc.stdout.count(': ok: final return') == 2, proc.stdout
  for agent in ('bc_all-batch_size=32', 'bc_all-batch_size=16'):
    assert os.path.exists(os.path.join(root, 'cheetah', f'{agent}_seed0', 'evaluation.csv'))
  with open(os.path.join(root, 'cheetah', 'bc_all-batch_size=16_seed0', 'run.json')) as f:
    assert json.load(f)['config']['batch_size'] == 16  # The grid's value over --config's.
  assert os.path.getsize(os.path.join(results, 'sweep_cheetah.png')) > 10_000
  with open(os.path.join(results, 'sweep_cheetah.csv'), newline='') as f:
    rows = {r['agent']: r for r in csv.DictReader(f)}
  assert set(rows) == {'bc_all[batch_size=32]', 'bc_all[batch_size=16]'}
  assert all(r['seeds'] == '1' and r['learner_steps'] == '20' for r in rows.values())

  # Each finished run's logs are kept beside the figures.
  assert loggers.last_logged_step(
      os.path.join(results, 'cheetah', 'bc_all-batch_size=16_seed0')) == 20

  # Again, not looking at the kept logs: every run is finished in its workdir, so each
  # only reports its stored final evaluation.
  again = subprocess.run(command + ['--nokeep_logs'], capture_output=True, text=True,
                         timeout=900)
  assert again.returncode == 0, again.stderr[-3000:]
  finals = lambda out: sorted(l.split(': ok: ', 1)[1] for l in out.splitlines() if ': ok: ' in l)
  assert finals(again.stdout) == finals(proc.stdout)

  # Again with the workdirs gone (a fresh clone of the committed results): the kept logs
  # mark every run done, so nothing runs and the table is drawn from them again.
  shutil.rmtree(root)
  with open(os.path.join(results, 'sweep_cheetah.csv')) as f:
    table = f.read()
  again = subprocess.run(command, capture_output=True, text=True, timeout=900)
  assert again.returncode == 0, again.stderr[-3000:]
  assert again.stdout.count('skipped') == 2 and ': ok: ' not in again.stdout, again.stdout
  assert not os.path.exists(os.path.join(root, 'cheetah'))
  with open(os.path.join(results, 'sweep_cheetah.csv')) as f:
    assert f.read() == table

  # Kept logs of another config are not passed off as this run's: one line, no run.
  changed = [a.replace('updates_per_call=5', 'updates_per_call=10') for a in command]
  again = subprocess.run(changed, capture_output=True, text=True, timeout=900)
  assert again.returncode != 0 and 'Traceback' not in again.stderr
  assert 'were made with another config (updates_per_call)' in again.stderr.splitlines()[-1]
  assert not os.path.exists(os.path.join(root, 'cheetah'))
