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
