"""The benchmark launchers run and end with their figure line (tiny budgets)."""

import os
import subprocess
import sys

import pytest

import helpers

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _launch(script, *flags):
  return subprocess.run([sys.executable, os.path.join(_ROOT, 'launch', 'benchmarks', script), *flags],
                        capture_output=True, text=True, timeout=600, cwd=_ROOT,
                        env=helpers.default_xla_environment())  # Timed as users run them.


def _run(script, *flags):
  result = _launch(script, *flags)
  assert result.returncode == 0, result.stderr[-2000:]
  return result.stdout.strip().splitlines()


@pytest.mark.slow
def test_learner_benchmark_prints_updates_per_second():
  lines = _run('benchmark.py', '--agent', 'bc_safe', '--calls', '2', '--warmup_calls', '1',
               '--num_transitions', '5000', '--set', 'hidden=32x32')
  assert lines[-1].startswith('updates_per_second: ') and float(lines[-1].split()[-1]) > 0
  assert any('overrides' in line and 'hidden' in line for line in lines)


@pytest.mark.slow
def test_online_benchmark_prints_env_steps_per_second():
  # One environment and one episode (the shortest run with a learner row): 47 s of CPU here
  # against 79 s for two environments' episodes. The lock-step of several environments is
  # tested in test_online_training.
  lines = _run('benchmark_online.py', '--domain', 'cheetah', '--num_envs', '1',
               '--update_calls', '2', '--warmup_steps', '500', '--measure_steps', '500')
  assert any(line.startswith('update_only_updates_per_second: ') for line in lines)
  assert lines[-1].startswith('env_steps_per_second: ') and float(lines[-1].split()[-1]) > 0


def test_an_online_benchmark_too_short_for_a_log_row_is_one_line():
  result = _launch('benchmark_online.py', '--num_envs', '2', '--warmup_steps', '400',
                   '--measure_steps', '400')
  assert result.returncode != 0 and 'Traceback' not in result.stderr
  assert result.stderr.strip().splitlines()[-1].startswith(
      'error: --warmup_steps + --measure_steps (800) must reach the end of an episode'), result.stderr


def test_the_test_benchmark_sums_each_tests_cpu_and_finds_the_one_that_waits(tmp_path):
  """benchmark_tests.py on a file of three tests: one spins the CPU, one sleeps, one waits
  for a child that spins; each row's CPU and wall time, and the one that waited."""
  (tmp_path / 'test_probe.py').write_text(
      'import subprocess, sys, time\n'
      'def _spin(seconds):\n'
      '  end = time.process_time() + seconds\n'
      '  while time.process_time() < end:\n'
      '    pass\n'
      'def test_spins():\n'
      '  _spin(0.5)\n'
      'def test_sleeps():\n'
      '  time.sleep(3.0)\n'
      'def test_child_spins():\n'
      '  subprocess.run([sys.executable, "-c", "import time\\nend = time.process_time() + 0.5\\n'
      'while time.process_time() < end: pass"], check=True)\n')
  output = tmp_path / 'rows'
  result = _launch('benchmark_tests.py', '--workers', '0', '--output', str(output), '--gap', '2',
                   '--', str(tmp_path / 'test_probe.py'), '-p', 'no:cacheprovider')
  assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
  sys.path.insert(0, os.path.join(_ROOT, 'launch', 'benchmarks'))
  try:
    import benchmark_tests
  finally:
    sys.path.pop(0)
  rows = {r['test'].split('::')[1]: r for r in benchmark_tests.read_rows(str(output))}
  assert set(rows) == {'test_spins', 'test_sleeps', 'test_child_spins'}
  assert 0.45 <= rows['test_spins']['own'] <= 1.0 and rows['test_spins']['children'] == 0.0
  assert rows['test_sleeps']['own'] < 0.3 and rows['test_sleeps']['wall'] >= 3.0
  assert rows['test_child_spins']['children'] >= 0.45 and rows['test_child_spins']['own'] < 0.5
  assert [test.split('::')[1] for _, test in benchmark_tests.waits(list(rows.values()), 2.0)] == [
      'test_sleeps']
  (name, cpu, wall, count), = benchmark_tests.by_file(list(rows.values()))
  assert name.endswith('test_probe.py') and count == 3 and cpu >= 1.0 and wall >= 4.0
  last = result.stdout.strip().splitlines()[-1]
  assert last.startswith('cpu_seconds: ') and float(last.split()[1]) >= 1.0, last
  # A second measurement into the same folder would mix two runs: refused in one line.
  again = _launch('benchmark_tests.py', '--workers', '0', '--output', str(output), '--',
                  str(tmp_path / 'test_probe.py'))
  assert again.returncode != 0 and 'Traceback' not in again.stderr
  assert again.stderr.strip().splitlines()[-1].startswith('error: '), again.stderr
