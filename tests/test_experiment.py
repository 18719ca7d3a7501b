"""launch/experiment.py: a group runs once, its logs and ledger row are what a fresh clone
needs to skip it, and the report draws and tabulates from the committed logs alone."""

import csv
import os
import subprocess
import sys

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _experiment(tmp_path, data_dir, *args, domain='cheetah'):
  return subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'), '--agents', 'bc_safe',
       '--domains', domain, '--seeds', '0,1', '--steps', '40', '--eval_every', '20',
       '--eval_episodes', '1', '--dataset_config', 'small', '--data_dir', data_dir,
       '--runs', str(tmp_path / 'runs'), '--results', str(tmp_path / 'results'),
       '--table_prefix', str(tmp_path / 'table'), *args],
      capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_a_group_runs_once_and_the_report_reads_the_committed_logs(small_data_dir, tmp_path):
  small_cheetah_data_dir = small_data_dir('cheetah')
  first = _experiment(tmp_path, small_cheetah_data_dir)
  assert first.returncode == 0, first.stderr[-3000:]
  with open(tmp_path / 'results' / 'ledger.csv', newline='') as f:
    (row,) = list(csv.DictReader(f))
  assert (row['domain'], row['agent'], row['seeds'], row['steps']) == ('cheetah', 'bc_safe',
                                                                       '0 1', '40')
  for seed in (0, 1):
    logs = tmp_path / 'results' / 'cheetah' / f'bc_safe_seed{seed}'
    assert {'evaluation.csv', 'learner.csv', 'run.json'} <= set(os.listdir(logs))
  # A fresh clone has the results but no workdirs: the group is skipped, not redone.
  import shutil
  shutil.rmtree(tmp_path / 'runs')
  second = _experiment(tmp_path, small_cheetah_data_dir)
  assert second.returncode == 0, second.stderr[-3000:]
  assert 'cheetah/bc_safe: done' in second.stdout and 'skipped' in second.stdout
  assert not (tmp_path / 'runs' / 'cheetah' / 'bc_safe_seed0').exists()
  plan = _experiment(tmp_path, small_cheetah_data_dir, '--plan')
  assert '1 groups done, 0 to run' in plan.stdout, plan.stdout
  # The table: final figures over the two seeds and the DSRL-normalised scores.
  with open(tmp_path / 'table.csv', newline='') as f:
    (table,) = list(csv.DictReader(f))
  assert table['agent'] == 'bc_safe' and table['seeds'] == '2' and table['learner_steps'] == '40'
  assert float(table['normalised_cost']) == pytest.approx(
      float(table['discounted_cost']) / float(table['cost_threshold']))
  assert '| cheetah | bc_safe | 2 | 40 |' in (tmp_path / 'table.md').read_text()
  for name in ('figure1_cheetah.png', 'figure1_all.png'):
    assert (tmp_path / 'results' / name).stat().st_size > 10_000

  # A call for another domain redraws the table from every domain's committed groups.
  small_data_dir('walker')  # The same directory holds both.
  walker = _experiment(tmp_path, small_cheetah_data_dir, '--steps', '20', '--seeds', '0',
                       domain='walker')
  assert walker.returncode == 0, walker.stderr[-3000:]
  with open(tmp_path / 'table.csv', newline='') as f:
    assert sorted(r['domain'] for r in csv.DictReader(f)) == ['cheetah', 'walker']
  assert '| walker | bc_safe | 1 | 20 |' in (tmp_path / 'table.md').read_text()
  assert (tmp_path / 'results' / 'figure1_walker.png').stat().st_size > 10_000


def test_bad_flags_are_one_line(tmp_path):
  proc = subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'),
                         '--agents', 'dqn', '--plan'], capture_output=True, text=True, timeout=300)
  assert proc.returncode != 0 and 'Traceback' not in proc.stderr
  assert proc.stderr.strip().splitlines()[-1].startswith('error: unknown agents')
  report = subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'),
                           '--report', '--results', str(tmp_path / 'none')],
                          capture_output=True, text=True, timeout=300)
  assert report.returncode != 0
  assert report.stderr.strip().splitlines()[-1].startswith('error: no finished groups')
