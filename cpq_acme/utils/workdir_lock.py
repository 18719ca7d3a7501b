"""One run per workdir: a run holds its workdir while it trains.

`hold(workdir)` writes `<workdir>/run.lock` naming the holder's host and pid, created
exclusively, and returns a `WorkdirLock` whose `release()` removes it (the run's own lock
only). A second run into a held workdir is refused with a one-line `WorkdirLockedError`
before it reads data or touches a checkpoint. A lock left by a run that was killed (its pid
no longer alive on this host) is taken over: the new holder writes its lock atomically over
the stale one and then reads it back, so of two runs taking over at once only the one
whose lock is there goes on. A lock of another host cannot be checked and is refused;
delete the file when that run is known to be gone.
"""

import json
import os
import socket
from typing import Optional

from cpq_acme import errors

LOCK_FILE = 'run.lock'


class WorkdirError(errors.ConfigError):
  """A workdir that cannot be used: not a folder, or held by another run (one line)."""


class WorkdirLockedError(WorkdirError):
  """Another live run holds the workdir (one line)."""


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # Alive, under another user.
    return True
  return True


def _read(path: str) -> Optional[dict]:
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


class WorkdirLock:
  """A held workdir; `release()` (idempotent) gives it back."""

  def __init__(self, path: str, holder: dict):
    self.path, self.holder = path, holder

  def release(self) -> None:
    if _read(self.path) == self.holder:
      try:
        os.remove(self.path)
      except FileNotFoundError:
        pass


def hold(workdir: str) -> WorkdirLock:
  """Holds `workdir` (creating it) for this process; raises WorkdirLockedError if a live
  run holds it."""
  try:
    os.makedirs(workdir, exist_ok=True)
  except (FileExistsError, NotADirectoryError):
    raise WorkdirError(f'workdir {workdir} cannot be a folder: it, or a folder above it, '
                       'is a file') from None
  path = os.path.join(workdir, LOCK_FILE)
  me = {'host': socket.gethostname(), 'pid': os.getpid()}
  try:
    fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    with os.fdopen(fd, 'w') as f:
      json.dump(me, f)
    return WorkdirLock(path, me)
  except FileExistsError:
    pass
  other = _read(path)
  if other == me:
    return WorkdirLock(path, me)
  if other and other.get('host') == me['host'] and _pid_alive(int(other.get('pid', -1))):
    raise WorkdirLockedError(
        f"{workdir} is held by a run still going (pid {other['pid']} on this host, "
        f'{path}): wait for it, stop it, or choose another --workdir')
  if other and other.get('host') != me['host']:
    raise WorkdirLockedError(
        f"{workdir} is held by a run on host {other.get('host')} (pid {other.get('pid')}): "
        f'delete {path} if that run is gone, or choose another --workdir')
  # Stale (its run was killed) or unreadable: take it over, then make sure it is ours.
  tmp = f'{path}.{os.getpid()}.tmp'
  with open(tmp, 'w') as f:
    json.dump(me, f)
  os.replace(tmp, path)
  if _read(path) != me:
    raise WorkdirLockedError(f'{workdir} was taken over by another run just now ({path})')
  return WorkdirLock(path, me)
