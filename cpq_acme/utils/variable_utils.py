"""A client that an actor uses to pull parameters from a VariableSource."""

from typing import Optional, Sequence

from cpq_acme import core


class VariableClient:
  """Caches parameters from a source and refreshes them every `update_period` calls."""

  def __init__(self, source: Optional[core.VariableSource], name: str = 'policy',
               update_period: int = 1, initial=None):
    self._source = source
    self._name = name
    self._period = max(1, update_period)
    self._calls = 0
    self._params = initial
    if self._params is None and source is not None:
      self.update_and_wait()

  @property
  def params(self):
    return self._params

  def update(self) -> None:
    """Refreshes the cached parameters every `update_period` calls."""
    self._calls += 1
    if self._calls >= self._period:
      self._calls = 0
      self.update_and_wait()

  def update_and_wait(self) -> None:
    """Refreshes the cached parameters now."""
    if self._source is not None:
      (self._params,) = self._source.get_variables([self._name])
