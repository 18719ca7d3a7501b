"""One run per workdir (`cpq_acme/utils/workdir_lock.py`) and the launcher's refusal."""

import json
import os
import socket
import subprocess
import sys

import pytest

from cpq_acme.utils import workdir_lock

import helpers


def _lock_of(workdir):
  with open(os.path.join(workdir, workdir_lock.LOCK_FILE)) as f:
    return json.load(f)


def _write_lock(workdir, **holder):
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, workdir_lock.LOCK_FILE), 'w') as f:
    json.dump(holder, f)


def test_a_run_holds_its_workdir_and_gives_it_back(tmp_path):
  workdir = str(tmp_path / 'run')
  lock = workdir_lock.hold(workdir)
  assert _lock_of(workdir) == {'host': socket.gethostname(), 'pid': os.getpid()}
  assert workdir_lock.hold(workdir).holder == lock.holder  # The same process: its own.
  lock.release()
  lock.release()  # Idempotent.
  assert not os.path.exists(os.path.join(workdir, workdir_lock.LOCK_FILE))


def test_a_live_holder_is_refused_and_a_dead_one_taken_over(tmp_path):
  workdir = str(tmp_path / 'run')
  sleeper = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
  try:
    _write_lock(workdir, host=socket.gethostname(), pid=sleeper.pid)
    with pytest.raises(workdir_lock.WorkdirLockedError, match=f'pid {sleeper.pid} on this host'):
      workdir_lock.hold(workdir)
  finally:
    sleeper.kill()
    sleeper.wait()
  lock = workdir_lock.hold(workdir)  # Its run is gone: taken over.
  assert _lock_of(workdir)['pid'] == os.getpid()
  lock.release()
  _write_lock(workdir, host='elsewhere', pid=1)
  with pytest.raises(workdir_lock.WorkdirLockedError, match='on host elsewhere'):
    workdir_lock.hold(workdir)
  # A release never removes another run's lock.
  lock.release()
  assert _lock_of(workdir)['host'] == 'elsewhere'


def test_a_workdir_that_is_a_file_is_one_line(tmp_path):
  path = tmp_path / 'file'
  path.write_text('x')
  for workdir in (str(path), str(path / 'seed_0')):
    with pytest.raises(workdir_lock.WorkdirError, match='cannot be a folder'):
      workdir_lock.hold(workdir)


def test_the_launcher_refuses_a_held_workdir_before_any_data(tmp_path):
  workdir = str(tmp_path / 'run')
  sleeper = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])
  try:
    _write_lock(workdir, host=socket.gethostname(), pid=sleeper.pid)
    # A data_dir with nothing in it: a run that got past the lock would build a dataset.
    result = subprocess.run(
        [sys.executable, os.path.join(helpers.REPO, 'launch', 'local.py'), '--agent', 'bc_safe',
         '--domain', 'cheetah', '--dataset', 'mixed_cheetah/small', '--data_dir',
         str(tmp_path / 'empty'), '--workdir', workdir, '--steps', '10'],
        capture_output=True, text=True, timeout=120)
  finally:
    sleeper.kill()
    sleeper.wait()
  assert result.returncode != 0
  lines = result.stderr.strip().splitlines()
  assert lines[-1].startswith('error: ') and 'is held by a run still going' in lines[-1]
  assert 'Traceback' not in result.stderr
  assert not os.path.exists(tmp_path / 'empty')
  assert not os.path.exists(os.path.join(workdir, 'run.json'))
