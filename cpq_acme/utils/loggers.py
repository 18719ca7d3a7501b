"""Loggers that write plottable figures: CSV, TensorBoard, or several."""

import csv
import os
from typing import Dict, Mapping, Sequence

import numpy as np


RUN_LOG_FILES = ('evaluation.csv', 'learner.csv', 'run.json')  # A run's plottable record.


def keep_run_logs(run_dir: str, target: str) -> str:
  """Copies a run's `RUN_LOG_FILES` (those it has) into `target` (the small record a
  results folder commits, without the checkpoints); returns `target`."""
  import shutil
  os.makedirs(target, exist_ok=True)
  for name in RUN_LOG_FILES:
    if os.path.exists(os.path.join(run_dir, name)):
      shutil.copy(os.path.join(run_dir, name), target)
  return target


def last_logged_step(run_dir: str, step_key: str = 'learner_steps') -> int:
  """The `step_key` of the last row of `run_dir/evaluation.csv` (0 when there is none)."""
  path = os.path.join(run_dir, 'evaluation.csv')
  if not os.path.exists(path):
    return 0
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  try:
    return int(float(rows[-1][step_key])) if rows else 0
  except (KeyError, ValueError):
    return 0


def to_numbers(data: Mapping) -> Dict[str, float]:
  """Converts device arrays and numpy scalars to Python floats (a host sync: log rarely)."""
  return {k: float(np.asarray(v)) for k, v in data.items()}


def write_table(path: str, rows: Sequence[Mapping]) -> str:
  """Writes `rows` (dicts with the first row's keys) as a CSV table at `path`; returns it."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'w', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
  return path


def check_table(path: str, fields: Sequence[str]) -> bool:
  """Whether `path` holds rows already; ValueError if they are of a table other than `fields`'s."""
  if not os.path.exists(path) or os.path.getsize(path) == 0:
    return False
  with open(path, newline='') as f:
    header = next(csv.reader(f), [])
  if header != list(fields):
    raise ValueError(f'{path} holds a table of other columns ({", ".join(header[:4])}, ...), '
                     f'not of {", ".join(fields[:4])}, ...: append to another file')
  return True


def append_row(path: str, fields: Sequence[str], row: Mapping) -> None:
  """Appends `row`, whose keys are exactly `fields`, to the CSV table at `path` in the order
  of `fields`, writing the header first when the file is new (a ledger or a results table
  that grows by rows). A file that holds another table is refused (ValueError), not mixed."""
  if set(row) != set(fields):
    raise ValueError(f'{path}: a row with fields {sorted(row)} for the table of {list(fields)}')
  new = not check_table(path, fields)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'a', newline='') as f:
    writer = csv.DictWriter(f, fieldnames=list(fields))
    if new:
      writer.writeheader()
    writer.writerow(row)


class CSVLogger:
  """Appends rows to `directory/label.csv`; new columns start a widened file."""

  def __init__(self, directory: str, label: str):
    os.makedirs(directory, exist_ok=True)
    self.path = os.path.join(directory, f'{label}.csv')
    self._fields = None
    if os.path.exists(self.path) and os.path.getsize(self.path) > 0:
      with open(self.path, newline='') as f:
        self._fields = next(csv.reader(f))

  def write(self, data: Mapping) -> None:
    row = to_numbers(data)
    if self._fields is None:
      self._fields = list(row)
      with open(self.path, 'w', newline='') as f:
        csv.writer(f).writerow(self._fields)
    elif set(row) - set(self._fields):
      self._widen(sorted(set(row) - set(self._fields)))
    with open(self.path, 'a', newline='') as f:
      csv.DictWriter(f, self._fields, restval='').writerow(row)

  def _widen(self, extra: Sequence[str]) -> None:
    with open(self.path, newline='') as f:
      rows = list(csv.DictReader(f))
    self._fields = self._fields + list(extra)
    tmp = self.path + '.tmp'
    with open(tmp, 'w', newline='') as f:
      w = csv.DictWriter(f, self._fields, restval='')
      w.writeheader()
      w.writerows(rows)
    os.replace(tmp, self.path)

  def close(self) -> None:
    pass


class TensorBoardLogger:
  """Writes every figure as a scalar summary at the step held in `step_key`."""

  def __init__(self, directory: str, label: str, step_key: str = 'step'):
    import tensorflow as tf  # Deferred: TensorFlow is only needed to write summaries.
    self._tf = tf
    self._writer = tf.summary.create_file_writer(os.path.join(directory, 'tensorboard', label))
    self._step_key = step_key
    self._count = 0

  def write(self, data: Mapping) -> None:
    row = to_numbers(data)
    step = int(row.get(self._step_key, self._count))
    self._count += 1
    with self._writer.as_default():
      for k, v in row.items():
        if k != self._step_key:
          self._tf.summary.scalar(k, v, step=step)
    self._writer.flush()

  def close(self) -> None:
    self._writer.close()


class Dispatcher:
  """Writes to several loggers."""

  def __init__(self, loggers: Sequence):
    self._loggers = list(loggers)

  def write(self, data: Mapping) -> None:
    for logger in self._loggers:
      logger.write(data)

  def close(self) -> None:
    for logger in self._loggers:
      logger.close()


def make_default_logger(directory: str, label: str, step_key: str = 'step',
                        tensorboard: bool = True) -> Dispatcher:
  """CSV and (optionally) TensorBoard under `directory`."""
  loggers = [CSVLogger(directory, label)]
  if tensorboard:
    loggers.append(TensorBoardLogger(directory, label, step_key))
  return Dispatcher(loggers)
