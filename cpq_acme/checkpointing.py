"""Checkpoints of any pytree of arrays: atomic writes, the newest few kept, resume from the latest."""

import glob
import os
import pickle
import re
from typing import Any, Optional, Tuple

import jax
import numpy as np

_PATTERN = 'ckpt_{:012d}.pkl'
_RE = re.compile(r'ckpt_(\d{12})\.pkl$')


class CorruptCheckpointError(RuntimeError):
  """Raised when a checkpoint file cannot be read back."""


class Checkpointer:
  """Saves `(step, state)` under `directory`; `restore_latest` returns the newest one."""

  def __init__(self, directory: str, max_to_keep: int = 3):
    self.directory = directory
    self._max_to_keep = max_to_keep
    os.makedirs(directory, exist_ok=True)

  def _paths(self):
    paths = [p for p in glob.glob(os.path.join(self.directory, 'ckpt_*.pkl')) if _RE.search(p)]
    return sorted(paths, key=lambda p: int(_RE.search(p).group(1)))

  def save(self, step: int, state: Any, extra: Optional[dict] = None) -> str:
    """Writes the state as numpy arrays; the file appears whole or not at all."""
    host_state = jax.tree_util.tree_map(np.asarray, jax.device_get(state))
    path = os.path.join(self.directory, _PATTERN.format(step))
    tmp = path + '.tmp'
    with open(tmp, 'wb') as f:
      pickle.dump({'step': step, 'state': host_state, 'extra': extra or {}}, f,
                  protocol=pickle.HIGHEST_PROTOCOL)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
    for old in self._paths()[:-self._max_to_keep]:
      os.remove(old)
    return path

  def latest_step(self) -> Optional[int]:
    paths = self._paths()
    return int(_RE.search(paths[-1]).group(1)) if paths else None

  def restore_latest(self) -> Optional[Tuple[int, Any, dict]]:
    """(step, state, extra) of the newest checkpoint, or None if there is none."""
    paths = self._paths()
    if not paths:
      return None
    try:
      with open(paths[-1], 'rb') as f:
        blob = pickle.load(f)
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError, TypeError) as e:
      # TypeError: a training state of another layout (a checkpoint of an older version).
      raise CorruptCheckpointError(f'cannot read checkpoint {paths[-1]}: {e}') from None
    return blob['step'], blob['state'], blob.get('extra', {})
