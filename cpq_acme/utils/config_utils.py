"""What every agent's config shares: the checks of its fields and command-line overrides.

The agents' configs are frozen dataclasses whose fields may be other config dataclasses
(a `cpq_acme.learning.lagrange.LagrangeConfig` for each multiplier). Two halves:

* Checks for `__post_init__` (`check`) and the cost limit l (`cost_limit`), each raising
  the config's own one-line error class.
* `from_dict`: a config back from its `dataclasses.asdict` form (a run's run.json).
* Overrides from the command line: `parse_overrides` turns `field=value` items (each
  possibly comma-separated, as `--config` flags give them) into one mapping, and
  `override` applies it to a config. Nested fields are named with dots
  (`alpha.learning_rate=1e-3`); each value is parsed to the type the dataclass declares
  for the field (bool, int, float, str, Optional[X], tuples written as 256x256), and a
  bad name or value is a one-line `ConfigOverrideError` naming the field.
"""

import dataclasses
import math
import types
import typing
from typing import Any, Dict, Iterable, Mapping, Optional, Sequence, Tuple, Type

from cpq_acme import errors

_BOOLS = {'true': True, '1': True, 'false': False, '0': False}


class ConfigOverrideError(errors.ConfigError):
  """A config override that names no field or whose value does not parse."""


# --- checks -------------------------------------------------------------------------------


def check(config: Any, error: Type[Exception], *,
          choices: Optional[Mapping[str, Sequence[str]]] = None,
          at_least_one: Sequence[str] = (), non_negative: Sequence[str] = (),
          unit_interval: Sequence[str] = (), widths: Sequence[str] = ()) -> None:
  """Raises `error` (one line) for the first field of `config` outside its range.

  Args:
    config: the dataclass instance to check.
    error: the exception class raised (the config's own).
    choices: field name -> the values it may take.
    at_least_one: integer fields that must be >= 1.
    non_negative: fields that must be >= 0; None (an unset optional field) passes.
    unit_interval: fields that must lie in [0, 1].
    widths: tuples of layer widths: non-empty, each >= 1.
  """
  for name, allowed in (choices or {}).items():
    if getattr(config, name) not in allowed:
      raise error(f'unknown {name} {getattr(config, name)!r}: choose one of '
                  f"{', '.join(allowed)}")
  for name in at_least_one:
    if getattr(config, name) < 1:
      raise error(f'{name} must be >= 1, got {getattr(config, name)}')
  for name in non_negative:
    if getattr(config, name) is not None and getattr(config, name) < 0:
      raise error(f'{name} must be >= 0, got {getattr(config, name)}')
  for name in unit_interval:
    if not 0.0 <= getattr(config, name) <= 1.0:
      raise error(f'{name} must lie in [0, 1], got {getattr(config, name)}')
  for name in widths:
    if not getattr(config, name) or min(getattr(config, name)) < 1:
      raise error(f'{name} must be a non-empty tuple of positive widths, '
                  f'got {getattr(config, name)}')


def cost_limit(config: Any, error: Type[Exception]) -> float:
  """l, `config.cost_threshold` as a float; `error` (one line) while it is unset."""
  if config.cost_threshold is None:
    raise error(f'{type(config).__name__}.cost_threshold is None: set it (the launcher uses '
                'environments.domain_spec(domain).cost_threshold)')
  return float(config.cost_threshold)


# --- overrides ----------------------------------------------------------------------------


def parse_overrides(items: Iterable[str]) -> Dict[str, str]:
  """{'field': 'value'} from `field=value` items, each possibly comma-separated.

  Every item adds to the mapping (repeated `--config` flags add up); a field named twice
  takes its later value. Names may be dotted (`alpha.learning_rate`); values stay text
  (`override` types them).
  """
  overrides = {}
  for item in items:
    for part in item.split(','):
      if not part.strip():
        continue
      key, sep, value = part.partition('=')
      if not sep or not key.strip():
        raise ConfigOverrideError(f'config override {part.strip()!r} is not field=value')
      overrides[key.strip()] = value.strip()
  return overrides


def parse_agent_overrides(items: Iterable[str], agents: Iterable[str],
                          known: Optional[Iterable[str]] = None,
                          flag: str = '--config') -> Dict[str, str]:
  """{agent: 'field=value,...'} from repeated `AGENT:field=value,...` items (the launchers
  that run several agents: a sweep, the experiment grid).

  Each agent's items are read by `parse_overrides` (they add up; a field given twice
  takes the later value). Items of a `known` agent that is not in `agents` are dropped
  (a preset can carry every agent's); an agent that is not known at all is an error.

  Raises:
    ConfigOverrideError: a malformed item, an agent not run, or a bad field=value.
  """
  overrides = {}
  for item in items:
    agent, sep, text = item.partition(':')
    if not sep or not text:
      raise ConfigOverrideError(f'{flag} wants AGENT:field=value,..., got {item!r}')
    if agent not in agents:
      if known is not None and agent in known:
        continue
      raise ConfigOverrideError(f'{flag} names {agent!r}, which is not in --agents')
    try:
      overrides.setdefault(agent, {}).update(parse_overrides([text]))
    except ConfigOverrideError as e:
      raise ConfigOverrideError(f'{flag} {item!r}: {e}') from None
  return {agent: format_overrides(o) for agent, o in overrides.items() if o}


def format_overrides(overrides: Mapping[str, str]) -> str:
  """The one `field=value,...` item that `parse_overrides` reads back as `overrides`."""
  return ','.join(f'{key}={value}' for key, value in overrides.items())


def override(config: Any, overrides: Mapping[str, str]) -> Any:
  """`config` with `overrides` (field name, dotted for nested configs -> text) applied.

  Each text is parsed to its field's declared type; the nested configs are rebuilt with
  `dataclasses.replace`, so every `__post_init__` check runs again.

  Raises:
    ConfigOverrideError: a name that is no field, a value that does not parse, or a config
      that refuses the new values (one line each).
  """
  paths = {tuple(key.split('.')): text for key, text in overrides.items()}
  return _override(config, paths, '', type(config).__name__)


def _override(config, overrides: Mapping[Tuple[str, ...], str], prefix: str, root: str):
  cls = type(config)
  hints = typing.get_type_hints(cls)
  fields = [f.name for f in dataclasses.fields(config)]
  where = f'{prefix[:-1]} (a {cls.__name__}) has' if prefix else 'fields:'
  changes, nested = {}, {}
  for path, text in overrides.items():
    name = prefix + '.'.join(path)
    head = path[0]
    if head not in fields:
      raise ConfigOverrideError(f'{root} has no field {name!r}; {where} '
                                f"{', '.join(sorted(prefix + f for f in fields))}")
    inner = _config_class(hints[head])
    if len(path) > 1:
      if inner is None:
        raise ConfigOverrideError(f'config field {prefix + head!r} has no fields ({name!r}): it '
                                  f'is {_describe(hints[head])}')
      nested.setdefault(head, {})[path[1:]] = text
    elif inner is not None and text.lower() != 'none':
      raise ConfigOverrideError(f'config field {name!r} is a {inner.__name__}: set its fields, '
                                f'as {name}.{dataclasses.fields(inner)[0].name}=...')
    else:
      changes[head] = parse_value(text, hints[head], name)
  for head, inner_overrides in nested.items():
    current = changes.get(head, getattr(config, head))
    if current is None:  # An unset optional config: start from its class's defaults.
      current = _config_class(hints[head])()
    changes[head] = _override(current, inner_overrides, f'{prefix}{head}.', root)
  try:
    return dataclasses.replace(config, **changes)
  except (TypeError, ValueError) as e:
    where = f'{root} {prefix[:-1]} (a {cls.__name__})' if prefix else root
    raise ConfigOverrideError(f'{where}: {e}') from None


def from_dict(cls: Type[Any], values: Mapping[str, Any]) -> Any:
  """The config of class `cls` that `dataclasses.asdict` (through JSON) wrote as `values`.

  Nested configs are rebuilt from their dicts and JSON lists become tuples; a field absent
  from `values` (a run of an older version) takes its default.

  Raises:
    ConfigOverrideError: a name that is no field of `cls`, or values the config refuses.
  """
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(values) - names)
  if unknown:
    raise ConfigOverrideError(f"{cls.__name__} has no field {unknown[0]!r}")
  fields = {}
  for name, value in values.items():
    inner = _config_class(hints[name])
    if inner is not None and isinstance(value, Mapping):
      value = from_dict(inner, value)
    elif isinstance(value, list):
      value = tuple(value)
    fields[name] = value
  try:
    return cls(**fields)
  except (TypeError, ValueError) as e:
    raise ConfigOverrideError(f'{cls.__name__}: {e}') from None


def _optional_inner(hint):
  """X of Optional[X] (also X | None), else None."""
  if typing.get_origin(hint) in (typing.Union, types.UnionType):
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if len(args) == 1 and len(typing.get_args(hint)) == 2:
      return args[0]
  return None


def _config_class(hint):
  """The dataclass of a field typed as a config (or an optional one), else None."""
  hint = _optional_inner(hint) or hint
  return hint if isinstance(hint, type) and dataclasses.is_dataclass(hint) else None


def _describe(hint) -> str:
  """What a value of type `hint` is written as, for error messages."""
  inner = _optional_inner(hint)
  if inner is not None:
    return f'{_describe(inner)} or none'
  if typing.get_origin(hint) is tuple:
    args = typing.get_args(hint)
    if len(args) == 2 and args[1] is Ellipsis:
      return f'{args[0].__name__}s joined by x (as 256x256)'
    if args and len(set(args)) == 1:
      return f'{len(args)} {args[0].__name__}s joined by x'
  names = {bool: 'a bool (true, false, 1 or 0)', int: 'an int', float: 'a finite float', str: 'a string'}
  if hint in names:
    return names[hint]
  return getattr(hint, '__name__', str(hint))


def parse_value(text: str, hint: Any, name: str) -> Any:
  """`text` parsed to the type `hint` of config field `name` (one-line error otherwise).

  bool: true/false/1/0; int; float; str as it is; Optional[X]: 'none' or an X; tuples:
  elements joined by x (ints also by -), e.g. 256x256 or 0.1x0.003x0.001.
  """
  text = text.strip()
  try:
    return _parse(text, hint)
  except (TypeError, ValueError):
    pass
  raise ConfigOverrideError(f'cannot parse {text!r} for config field {name!r}: expected '
                            f'{_describe(hint)}')


def _parse(text: str, hint: Any) -> Any:
  inner = _optional_inner(hint)
  if inner is not None:
    return None if text.lower() == 'none' else _parse(text, inner)
  if hint is bool:
    return _BOOLS[text.lower()] if text.lower() in _BOOLS else _fail(text)
  if hint is float:  # NaN and infinities are never a setting: refused here, in one line.
    value = float(text)
    return value if math.isfinite(value) else _fail(text)
  if hint in (int, str):
    return hint(text)
  if typing.get_origin(hint) is tuple:
    args = typing.get_args(hint)
    variable = len(args) == 2 and args[1] is Ellipsis
    if args and set(args) <= {int, Ellipsis}:  # Widths: 256x256 or 256-256.
      text = text.replace('-', 'x')
    parts = [p.strip() for p in text.split('x') if p.strip()]
    element_types = (args[0],) * len(parts) if variable else args
    if len(parts) != len(element_types):
      _fail(text)
    return tuple(_parse(p, t) for p, t in zip(parts, element_types))
  return _fail(text)


def _fail(text: str):
  raise ValueError(text)
