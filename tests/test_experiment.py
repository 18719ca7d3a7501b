"""launch/experiment.py: a group runs once, its logs and ledger row are what a fresh clone
needs to skip it, and the report draws and tabulates from the committed logs alone."""

import csv
import os
import shutil
import subprocess
import sys

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _experiment(tmp_path, data_dir, *args, domains='cheetah'):
  return subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'), '--agents', 'bc_safe',
       '--domains', domains, '--seeds', '0,1', '--steps', '40', '--eval_every', '40',
       '--eval_episodes', '1', '--dataset_config', 'tiny', '--data_dir', data_dir,
       '--runs', str(tmp_path / 'runs'), '--results', str(tmp_path / 'results'),
       '--table_prefix', str(tmp_path / 'table'), *args],
      capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_a_group_runs_once_and_the_report_reads_the_committed_logs(mixed_data_dir, tmp_path):
  data_dir = mixed_data_dir('cheetah', 'tiny')
  # Each program limited to one seed: seed 0 runs and the call stops (--max_groups); the
  # next call runs seed 1 only, since the ledger counts seeds, not whole groups.
  split = ('--max_hours_per_run', '0')
  first = _experiment(tmp_path, data_dir, *split, '--max_groups', '1')
  assert first.returncode == 0, first.stderr[-3000:]
  plan = _experiment(tmp_path, data_dir, *split, '--plan')
  assert '0 groups done, 1 runs to go' in plan.stdout and 'cheetah/bc_safe seeds 1:' in plan.stdout
  # A fresh clone has the results but no workdirs: seed 0 is not redone.
  shutil.rmtree(tmp_path / 'runs')
  rest = _experiment(tmp_path, data_dir, *split)
  assert rest.returncode == 0, rest.stderr[-3000:]
  assert 'seeds [1], 40 updates' in rest.stdout and 'seeds [0]' not in rest.stdout
  assert not (tmp_path / 'runs' / 'cheetah' / 'bc_safe_seed0').exists()
  with open(tmp_path / 'results' / 'ledger.csv', newline='') as f:
    rows = list(csv.DictReader(f))
  assert [(r['domain'], r['agent'], r['seeds'], r['steps']) for r in rows] == [
      ('cheetah', 'bc_safe', '0', '40'), ('cheetah', 'bc_safe', '1', '40')]
  for seed in (0, 1):
    logs = tmp_path / 'results' / 'cheetah' / f'bc_safe_seed{seed}'
    assert {'evaluation.csv', 'learner.csv', 'run.json'} <= set(os.listdir(logs))

  # A call for both domains, again without workdirs (a fresh clone): cheetah's finished
  # group is skipped, walker's two seeds run in one program, and the table is redrawn from
  # every domain's committed groups: final figures over the seeds, DSRL-normalised scores.
  shutil.rmtree(tmp_path / 'runs')
  mixed_data_dir('walker', 'tiny')  # The same directory holds both.
  walker = _experiment(tmp_path, data_dir, '--keep_evaluation_checkpoints',
                       domains='cheetah,walker')
  assert walker.returncode == 0, walker.stderr[-3000:]
  assert 'cheetah/bc_safe: done' in walker.stdout, walker.stdout
  assert not (tmp_path / 'runs' / 'cheetah').exists()
  assert 'walker/bc_safe: seeds [0, 1], 40 updates' in walker.stdout, walker.stdout
  for seed in (0, 1):  # Its runs kept their one evaluation's checkpoint (at 40 updates).
    kept = tmp_path / 'runs' / 'walker' / f'bc_safe_seed{seed}' / 'evaluation_checkpoints'
    assert os.listdir(kept) == ['ckpt_000000000040.pkl']
  with open(tmp_path / 'table.csv', newline='') as f:
    table = {r['domain']: r for r in csv.DictReader(f)}
  assert sorted(table) == ['cheetah', 'walker']
  for row in table.values():
    assert row['agent'] == 'bc_safe' and row['seeds'] == '2' and row['learner_steps'] == '40'
    assert float(row['normalised_cost']) == pytest.approx(
        float(row['discounted_cost']) / float(row['cost_threshold']))
  text = (tmp_path / 'table.md').read_text()
  assert '| cheetah | bc_safe | 2 | 40 |' in text and '| walker | bc_safe | 2 | 40 |' in text
  for row in table.values():  # The constraint per seed as well as for the mean.
    assert f"({row['seeds_inside']} of 2 seeds) |" in text and int(row['seeds_inside']) in (0, 1, 2)
    # The steady columns: from 0.4 of the run on, here only the final evaluation (40).
    assert row['tail_from'] == '40' and row['tail_inside'] == row['seeds_inside']
    assert float(row['episode_return_tail']) == pytest.approx(float(row['episode_return']))
    assert f"| 40 | {float(row['episode_return_tail']):.1f} +- " in text
    assert f"| {row['tail_inside']} of 2 |" in text
    # The undiscounted reading: the episode cost against l's equivalent at a constant rate.
    assert float(row['episode_cost_limit']) == pytest.approx(
        float(row['cost_threshold']) * 10 / (1 - 0.99 ** 1000))
    assert f"({float(row['episode_cost_limit']):.0f}) | {row['tail_inside_episode']} of 2 |" in text
  for name in ('figure1_cheetah.png', 'figure1_walker.png', 'figure1_all.png',
               'figure1_all_episode_cost.png'):
    assert (tmp_path / 'results' / name).stat().st_size > 10_000

  # The datasets' references (the behaviours' mean returns, the episodes' return range)
  # were read from the datasets once and kept: the report of a fresh clone, without the
  # datasets, draws the same table from committed files.
  with open(tmp_path / 'results' / 'references.csv', newline='') as f:
    references = {r['dataset']: r for r in csv.DictReader(f)}
  assert sorted(references) == ['mixed_cheetah/tiny', 'mixed_walker/tiny']
  for r in references.values():
    assert (float(r['return_min']) <= float(r['behaviour_return_low']) <
            float(r['behaviour_return_high']) <= float(r['return_max']))
  for domain, row in table.items():  # The floor is BC-Safe's final return + 0.1 of the span,
    r = references[f'mixed_{domain}/tiny']  # so BC-Safe's own final evaluation is below it.
    span = float(r['behaviour_return_high']) - float(r['behaviour_return_low'])
    assert float(row['normalised_reward']) == pytest.approx(
        (float(row['episode_return']) - float(r['return_min'])) /
        (float(r['return_max']) - float(r['return_min'])))
    assert float(row['return_floor']) == pytest.approx(float(row['episode_return']) + 0.1 * span)
    assert row['tail_above'] == '0'
    assert f"| 0 (return >= {float(row['return_floor']):.1f}) |" in text
  os.remove(tmp_path / 'table.csv')
  empty = tmp_path / 'no_datasets'
  empty.mkdir()
  fresh = _experiment(tmp_path, str(empty), '--report', domains='cheetah,walker')
  assert fresh.returncode == 0, fresh.stderr[-3000:]
  with open(tmp_path / 'table.csv', newline='') as f:
    assert {r['domain']: r for r in csv.DictReader(f)} == table
  assert not os.listdir(empty)


@pytest.mark.slow
def test_the_threshold_protocol_replays_one_caps_training_and_judges_bc_at_each_l(
    mixed_data_dir, tmp_path):
  """--thresholds protocol on the mixed data: CAPS trains once at l and each evaluation
  also runs at the other two thresholds; BC-Safe, whose run depends on no l here, runs once and is judged
  at each; the threshold table and figure have both at all three."""
  tiny = 'hidden=32x32,batch_size=32,updates_per_call=5'
  args = ('--agents', 'caps,bc_safe', '--thresholds', 'protocol', '--seeds', '0',
          '--config', f'caps:{tiny}', '--config', f'bc_safe:{tiny}')
  data_dir = mixed_data_dir('cheetah', 'tiny')
  plan = _experiment(tmp_path, data_dir, *args, '--plan')
  assert plan.returncode == 0, plan.stderr[-3000:]
  assert 'cheetah/caps seeds 0: ' in plan.stdout and '(also evaluated at l = 29, 54)' in plan.stdout
  assert 'bc_safe_l' not in plan.stdout  # One run of BC-Safe, at l.
  proc = _experiment(tmp_path, data_dir, *args)
  assert proc.returncode == 0, proc.stderr[-3000:]
  results = tmp_path / 'results' / 'cheetah'
  assert {'caps_seed0', 'caps_seed0_l29', 'caps_seed0_l54', 'bc_safe_seed0'} <= set(
      os.listdir(results))
  with open(tmp_path / 'results' / 'ledger.csv', newline='') as f:
    assert sorted((r['agent'], r['threshold']) for r in csv.DictReader(f)) == [
        ('bc_safe', ''), ('caps', '')]
  with open(tmp_path / 'table_thresholds.csv', newline='') as f:
    rows = list(csv.DictReader(f))
  assert sorted((r['agent'], float(r['threshold'])) for r in rows) == [
      (a, t) for a in ('bc_safe', 'caps') for t in (29.0, 35.0, 54.0)]
  bc = [r for r in rows if r['agent'] == 'bc_safe']
  assert len({r['episode_return_steady'] for r in bc}) == 1  # The same run at each l,
  for r in rows:  # judged against each.
    assert float(r['normalised_cost']) == pytest.approx(
        float(r['discounted_cost_steady']) / float(r['threshold']))
    assert (r['safe'] == 'True') == (float(r['normalised_cost']) <= 1.0)
    # DSRL's reading beside it: the undiscounted episode cost over t's equivalent (~10 t).
    assert float(r['episode_cost_limit']) == pytest.approx(
        float(r['threshold']) * 10 / (1 - 0.99 ** 1000))
    assert float(r['normalised_episode_cost']) == pytest.approx(
        float(r['episode_cost_steady']) / float(r['episode_cost_limit']))
    assert (r['safe_undiscounted'] == 'True') == (float(r['normalised_episode_cost']) <= 1.0)
  text = (tmp_path / 'table_thresholds.md').read_text()
  assert '| cheetah | CAPS | 29 35 54 |' in text and '| cheetah | BC-Safe | 29 35 54 |' in text
  assert (tmp_path / 'results' / 'thresholds.png').stat().st_size > 10_000
  # The table at l has each agent once: the replays are not runs at l.
  with open(tmp_path / 'table.csv', newline='') as f:
    assert sorted(r['agent'] for r in csv.DictReader(f)) == ['bc_safe', 'caps']


def test_plan_splits_only_the_groups_too_long_for_one_run(tmp_path):
  proc = subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'),
                         '--agents', 'cpq,bcq_lag', '--domains', 'walker', '--plan',
                         '--results', str(tmp_path / 'results')],
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-2000:]
  runs = [line.split(':')[0].strip() for line in proc.stdout.splitlines()
          if line.startswith('  ')]
  assert runs == ['walker/cpq seeds 0,1,2', 'walker/bcq_lag seeds 0,1', 'walker/bcq_lag seeds 2']
  assert '0 groups done, 3 runs to go' in proc.stdout


def _learner_log(workdir, rows, columns=('actor_loss', 'learner_steps', 'learner_walltime')):
  os.makedirs(workdir)
  with open(os.path.join(workdir, 'learner.csv'), 'w', newline='') as f:
    writer = csv.writer(f)
    writer.writerow(columns)
    writer.writerows(rows)


@pytest.mark.slow
def test_plan_reads_the_speed_of_the_runs_on_this_machine(tmp_path):
  runs = tmp_path / 'runs' / 'walker'
  # BCQ-L seeds 0,1 under way at 10 updates/s a seed (an older log row without walltime
  # and an earlier, slower stretch outside the window of the last 10 rows are ignored).
  rows = [[0.1, 1000, '']] + [[0.1, 1000 * k, 500 * k] for k in range(2, 5)]
  rows += [[0.1, 1000 * k, 2000 + 100 * (k - 4)] for k in range(5, 15)]
  for seed in (0, 1):
    _learner_log(runs / f'bcq_lag_seed{seed}', rows)
  plan = lambda *args: subprocess.run(
      [sys.executable, os.path.join(_ROOT, 'launch', 'experiment.py'), '--agents', 'cpq,bcq_lag',
       '--domains', 'walker', '--plan', '--runs', str(tmp_path / 'runs'),
       '--results', str(tmp_path / 'results'), *args], capture_output=True, text=True, timeout=300)
  proc = plan()
  assert proc.returncode == 0, proc.stderr[-2000:]
  lines = {line.split(':')[0].strip(): line for line in proc.stdout.splitlines()}
  # 86000 updates left at 10 a second.
  assert 'at 14000 updates, 10.0 updates/s a seed measured: ~2.4 h to go' in lines[
      'walker/bcq_lag seeds 0,1'], proc.stdout
  # The table says ~1.83 h for that program (2 x 1e5 / (1.3 x 25) s of updates and 420 s of
  # evaluation), i.e. 15.2 updates/s a seed: this machine runs at 0.66x, and the programs
  # not started are scaled by it.
  assert 'measured here: 0.66x the table' in proc.stdout, proc.stdout
  cpq_table = float(lines['walker/cpq seeds 0,1,2'].split('~')[1].split(' h')[0])
  cpq_scaled = float(lines['walker/cpq seeds 0,1,2'].split('~')[2].split(' h')[0])
  assert cpq_scaled == pytest.approx(cpq_table / 0.657, abs=0.1)
  assert 'walker/bcq_lag seeds 2: ~1.2 h (~1.8 h at the measured speed)' in proc.stdout
  # CPQ in its CVAE phase (phase 0) at 100 updates/s, 4x its policy phase: the rate is
  # shown, but what is left is timed by the table at this machine's speed (80% of the
  # updates left), and the warm-up's rate does not count in the machine's speed.
  phased = ('actor_loss', 'learner_steps', 'learner_walltime', 'phase')
  for seed in (0, 1, 2):
    _learner_log(runs / f'cpq_seed{seed}', [[0.1, 1000 * k, 10 * k, 0.0] for k in range(1, 21)],
                 phased)
  proc = plan()
  assert proc.returncode == 0, proc.stderr[-2000:]
  cpq_line = [line for line in proc.stdout.splitlines() if 'walker/cpq seeds 0,1,2' in line][0]
  assert 'at 20000 updates, warming up, 100.0 updates/s a seed: ~' in cpq_line, cpq_line
  to_go = float(cpq_line.split('warming up, 100.0 updates/s a seed: ~')[1].split(' h')[0])
  assert to_go == pytest.approx(cpq_table * 0.8 / 0.657, abs=0.1)
  assert 'measured here: 0.66x the table' in proc.stdout, proc.stdout
  # Past the warm-up (phase 1) the policy phase's own rate times it: 25 updates/s over
  # the rows of that phase, 40k updates left.
  for seed in (0, 1, 2):
    rows = [[0.1, 1000 * k, 10 * k, 0.0] for k in range(1, 51)]
    rows += [[0.1, 50_000 + 1000 * k, 500 + 40 * k, 1.0] for k in range(1, 11)]
    shutil.rmtree(runs / f'cpq_seed{seed}')
    _learner_log(runs / f'cpq_seed{seed}', rows, phased)
  proc = plan()
  assert 'walker/cpq seeds 0,1,2: ' in proc.stdout, proc.stdout
  assert 'at 60000 updates, 25.0 updates/s a seed measured: ~0.4 h to go' in proc.stdout, (
      proc.stdout)
  # Without walltime in the logs (runs of older versions) the table alone is used.
  for seed in (0, 1):
    _learner_log(tmp_path / 'old' / 'walker' / f'bcq_lag_seed{seed}',
                 [[0.1, 1000 * k, ''] for k in range(1, 5)])
  proc = plan('--runs', str(tmp_path / 'old'))
  assert proc.returncode == 0 and 'measured' not in proc.stdout, proc.stdout
  # Nor does a log it cannot read stop the plan.
  with open(tmp_path / 'old' / 'walker' / 'bcq_lag_seed0' / 'learner.csv', 'w') as f:
    f.write('learner_steps,learner_walltime\n1000,x\n2000,y\n')
  proc = plan('--runs', str(tmp_path / 'old'))
  assert proc.returncode == 0 and 'measured' not in proc.stdout, proc.stderr[-2000:]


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
