"""Checkpoints of any pytree of arrays: atomic writes, the newest few kept, resume from the latest."""

import glob
import os
import pickle
import re
import shutil
from typing import Any, List, Optional, Tuple

import jax
import numpy as np

from cpq_acme import errors

_PATTERN = 'ckpt_{:012d}.pkl'
_RE = re.compile(r'ckpt_(\d{12})\.pkl$')


class CorruptCheckpointError(errors.RunError):
  """Raised when a checkpoint file cannot be read back."""


# Where the core's modules were before they were grouped into subpackages: checkpoints
# written then (the committed SAC learner checkpoints that behaviour training starts from,
# `train_behavior.py --init_from`) name their training-state classes by those paths.
_MOVED_MODULES = {
    f'cpq_acme.{module}': f'cpq_acme.{package}.{module}'
    for package, modules in {
        'datasets': ('data', 'dsrl'),
        'acting': ('actors', 'adders', 'replay', 'environment_loop', 'behaviour_policy'),
        'learning': ('networks', 'critics', 'lagrange', 'learning_utils', 'cvae', 'bcq',
                     'ood_detector', 'seed_group', 'fqe'),
        'evaluators': ('evaluation', 'remote_evaluation'),
        'utils': ('loggers', 'checkpointing', 'workdir_lock', 'config_utils', 'variable_utils'),
        'experiments': ('offline_training', 'online_training'),
    }.items() for module in modules}


class _Unpickler(pickle.Unpickler):
  """Reads a checkpoint, finding a class of a moved module (`_MOVED_MODULES`) at its place."""

  def find_class(self, module, name):
    return super().find_class(_MOVED_MODULES.get(module, module), name)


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

  def steps(self) -> List[int]:
    """The learner steps of the checkpoints kept, oldest first."""
    return [int(_RE.search(p).group(1)) for p in self._paths()]

  def keep(self, step: int, directory: str) -> str:
    """A copy of the checkpoint of `step` in `directory`, beyond this checkpointer's pruning
    (a hard link where the file system allows, else a copy); it appears whole or not at all,
    replacing one of the same step, and `Checkpointer(directory)` reads it back."""
    source = os.path.join(self.directory, _PATTERN.format(step))
    os.makedirs(directory, exist_ok=True)
    kept = os.path.join(directory, _PATTERN.format(step))
    tmp = kept + '.tmp'
    if os.path.exists(tmp):
      os.remove(tmp)
    try:
      os.link(source, tmp)
    except OSError:
      shutil.copyfile(source, tmp)
    os.replace(tmp, kept)
    return kept

  def latest_step(self) -> Optional[int]:
    steps = self.steps()
    return steps[-1] if steps else None

  def restore(self, step: int) -> Tuple[int, Any, dict]:
    """(step, state, extra) of the checkpoint of `step`, which must be one of `steps()`."""
    path = os.path.join(self.directory, _PATTERN.format(step))
    if not os.path.isfile(path):
      raise CorruptCheckpointError(f'{self.directory} has no checkpoint of step {step}; it has '
                                   f'{self.steps() or "none"}')
    try:
      with open(path, 'rb') as f:
        blob = _Unpickler(f).load()
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError, TypeError,
            ModuleNotFoundError) as e:
      # TypeError: a training state of another layout (a checkpoint of an older version).
      raise CorruptCheckpointError(f'cannot read checkpoint {path}: {e}') from None
    return blob['step'], blob['state'], blob.get('extra', {})

  def restore_latest(self) -> Optional[Tuple[int, Any, dict]]:
    """(step, state, extra) of the newest checkpoint, or None if there is none."""
    step = self.latest_step()
    return None if step is None else self.restore(step)
