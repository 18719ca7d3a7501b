"""The one base class of the errors a user can cause or fix: bad input or a stopped run.

Every launcher catches `UserError` once and prints its message as one line, `error: ...`,
with a non-zero exit, never a traceback. The library raises a subclass of it for a bad
name, count or value, a missing or corrupt file, and a run that cannot go on (a non-finite
loss, a held workdir). An error of this suite's own making (a bug) is not a `UserError`
and keeps its traceback. The subclasses below keep a standard base beside it, so code that
catches `ValueError` still catches a bad value.
"""


class UserError(Exception):
  """Bad input or a stopped run: its message is one line that says what to change."""


class ConfigError(UserError, ValueError):
  """A config field, flag or name that cannot be: an unknown name, a count below 1, a
  rate that is not a finite positive number, fields that contradict each other."""


class DataError(UserError, ValueError):
  """A dataset or file that is missing, corrupt or of another domain or shape."""


class RunError(UserError, RuntimeError):
  """A run that cannot start or go on: its workdir is held or holds another run, its
  checkpoint is corrupt, its loss became non-finite."""


def check_domain(domain: str) -> str:
  """`environments.check_domain`, an unknown name raised as a ConfigError: the
  environments layer sits below the core and keeps its own `UnknownDomainError`."""
  import environments  # pylint: disable=g-import-not-at-top
  try:
    return environments.check_domain(domain)
  except environments.UnknownDomainError as e:
    raise ConfigError(str(e)) from None
