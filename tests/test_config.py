"""cpq_acme.utils.config_utils: field checks, and `field=value` overrides typed by the dataclass."""

import dataclasses
from typing import Optional, Tuple

import pytest

import environments
from cpq_acme.utils import config_utils
from cpq_acme.learning import lagrange
from cpq_acme.agents import cpq
from cpq_acme.agents import registry


class _Error(ValueError):
  pass


@dataclasses.dataclass(frozen=True)
class _Inner:
  rate: float = 1e-3
  gains: Tuple[float, float, float] = (0.1, 0.003, 0.001)

  def __post_init__(self):
    if self.rate < 0:
      raise _Error(f'rate must be >= 0, got {self.rate}')


@dataclasses.dataclass(frozen=True)
class _Config:
  flag: bool = False
  count: int = 3
  scale: float = 0.5
  name: str = 'a'
  size: Optional[int] = None
  limit: Optional[float] = None
  hidden: Tuple[int, ...] = (256, 256)
  weights: Tuple[float, ...] = (1.0,)
  inner: _Inner = _Inner()
  maybe: Optional[_Inner] = None


def _override(**overrides):
  return config_utils.override(_Config(), overrides)


def _text(value):
  """A field value written as on the command line."""
  if isinstance(value, bool):
    return str(value).lower()
  if value is None:
    return 'none'
  if isinstance(value, tuple):
    return 'x'.join(str(v) for v in value)
  return str(value)


def _leaves(config, prefix=''):
  """{dotted name: value} of every field that is not itself a config."""
  leaves = {}
  for field in dataclasses.fields(config):
    value = getattr(config, field.name)
    if dataclasses.is_dataclass(value):
      leaves.update(_leaves(value, f'{prefix}{field.name}.'))
    else:
      leaves[prefix + field.name] = value
  return leaves


# --- parse_overrides ----------------------------------------------------------------------


def test_overrides_add_up_over_items_and_commas_and_the_later_value_wins():
  items = ['cvae_steps=1000', 'beta=0.05, alpha.learning_rate=1e-3', ' hidden = 64x64 ,',
           'cvae_steps=2000']
  assert config_utils.parse_overrides(items) == {
      'cvae_steps': '2000', 'beta': '0.05', 'alpha.learning_rate': '1e-3', 'hidden': '64x64'}
  assert config_utils.parse_overrides([]) == {}
  overrides = {'a': '1', 'b.c': '2x3'}
  assert config_utils.parse_overrides([config_utils.format_overrides(overrides)]) == overrides


@pytest.mark.parametrize('item', ['cvae_steps', '=3', 'beta=0.5,cvae_steps'])
def test_an_item_without_field_and_value_is_a_one_line_error(item):
  with pytest.raises(config_utils.ConfigOverrideError, match='is not field=value') as e:
    config_utils.parse_overrides([item])
  assert '\n' not in str(e.value)


# --- override: values typed from the dataclass' field types -------------------------------


def test_values_take_the_declared_type_not_the_current_values():
  config = _override(flag='True', count='7', scale='2', name='b', size='8', limit='1.5',
                     hidden='32x16', weights='0.5x-1e-3')
  assert config == dataclasses.replace(_Config(), flag=True, count=7, scale=2.0, name='b',
                                       size=8, limit=1.5, hidden=(32, 16), weights=(0.5, -1e-3))
  assert type(config.size) is int and type(config.scale) is float  # Optional[int] stays int.
  assert _override(flag='0', size='none', hidden='8-8').flag is False
  assert _override(size='none').size is None
  assert _override(hidden='8-8').hidden == (8, 8)  # Widths may also be joined by '-'.


def test_dotted_names_set_nested_configs_and_keep_their_other_fields():
  config = _override(**{'inner.rate': '0.1', 'inner.gains': '1x0.2x0', 'count': '1'})
  assert config.inner == _Inner(rate=0.1, gains=(1.0, 0.2, 0.0)) and config.count == 1
  assert _override(**{'inner.rate': '0.1'}).inner.gains == (0.1, 0.003, 0.001)
  assert _override(**{'maybe.rate': '0.2'}).maybe == _Inner(rate=0.2)  # From the defaults.
  assert _override(maybe='none').maybe is None


@pytest.mark.parametrize('name,text,expected', [
    ('flag', 'yes', 'a bool'), ('count', '2.5', 'an int'), ('scale', 'fast', 'a finite float'),
    ('size', '2.5', 'an int or none'), ('hidden', '32xa', 'ints joined by x'),
    ('inner.gains', '0.1x0.2', '3 floats joined by x'), ('inner.rate', 'x', 'a finite float'),
])
def test_a_bad_value_names_the_field_and_the_expected_type(name, text, expected):
  with pytest.raises(config_utils.ConfigOverrideError) as e:
    _override(**{name: text})
  message = str(e.value)
  assert '\n' not in message
  assert f'cannot parse {text!r} for config field {name!r}: expected {expected}' in message


@pytest.mark.parametrize('name,text,message', [
    ('nonsense', '1', "_Config has no field 'nonsense'; fields: count, flag, hidden"),
    ('inner.lr', '1', "_Config has no field 'inner.lr'; inner (a _Inner) has inner.gains, "
                      'inner.rate'),
    ('scale.x', '1', "config field 'scale' has no fields ('scale.x'): it is a finite float"),
    ('inner', '1', "config field 'inner' is a _Inner: set its fields, as inner.rate=..."),
    ('inner.rate', '-1', '_Config inner (a _Inner): rate must be >= 0, got -1.0'),
])
def test_a_bad_name_or_a_refused_value_is_a_one_line_error(name, text, message):
  with pytest.raises(config_utils.ConfigOverrideError) as e:
    _override(**{name: text})
  assert message in str(e.value) and '\n' not in str(e.value)


@pytest.mark.parametrize('agent', registry.AGENTS)
def test_every_field_of_every_agent_parses_back_from_its_own_text(agent):
  config = registry.make_config(agent, {})
  leaves = _leaves(config)
  assert registry.make_config(agent, {k: _text(v) for k, v in leaves.items()}) == config


def test_a_config_comes_back_from_its_json_dict():
  import json
  config = _Config(hidden=(64, 32), inner=_Inner(rate=0.5), maybe=_Inner(gains=(1.0, 2.0, 3.0)))
  values = json.loads(json.dumps(dataclasses.asdict(config)))
  assert config_utils.from_dict(_Config, values) == config
  del values['count']  # A field an older run did not write: its default.
  assert config_utils.from_dict(_Config, values) == config
  with pytest.raises(config_utils.ConfigOverrideError, match="_Config has no field 'speed'"):
    config_utils.from_dict(_Config, {**values, 'speed': 1})
  with pytest.raises(config_utils.ConfigOverrideError, match='rate must be >= 0'):
    config_utils.from_dict(_Config, {**values, 'inner': {'rate': -1.0}})


@pytest.mark.parametrize('agent', registry.AGENTS)
def test_every_agents_config_comes_back_from_its_run_json_form(agent):
  import json
  config = registry.make_config(agent, {}, domain='hopper')
  values = json.loads(json.dumps(dataclasses.asdict(config), default=str))
  config_cls, _, _ = registry.get(agent)
  assert config_utils.from_dict(config_cls, values) == config


@pytest.mark.parametrize('agent', registry.AGENTS)
def test_a_schedule_is_fitted_to_the_run_or_warned_about(agent):
  config = registry.make_config(agent, {}, domain='hopper')
  fitted = registry.fitted_schedule(agent, config, 30_000, {})
  if not hasattr(config, 'total_updates'):  # No schedule of fixed length: nothing to fit.
    assert fitted == {} and registry.schedule_warning(agent, config, 30_000) is None
    return
  assert config_utils.override(config, fitted).total_updates() == 30_000
  assert registry.schedule_warning(agent, config_utils.override(config, fitted), 30_000) is None
  # The default schedule (500k) in a shorter run stops inside it; in a longer one, idles after.
  assert registry.schedule_warning(agent, config, 30_000).endswith('the run stops inside it')
  assert 'leave the learner unchanged' in registry.schedule_warning(
      agent, config, 2 * config.total_updates())
  # A phase length the user set keeps the user's schedule.
  assert registry.fitted_schedule(agent, config, 30_000, {'fqe_steps': '10'}) == {}


# --- checks -------------------------------------------------------------------------------


def test_checks_raise_the_configs_own_one_line_errors():
  @dataclasses.dataclass(frozen=True)
  class C:
    kind: str = 'a'
    n: int = 1
    cost_threshold: Optional[float] = None
    tau: float = 0.5
    hidden: Tuple[int, ...] = (4,)

  def check(**fields):
    config_utils.check(C(**fields), _Error, choices={'kind': ('a', 'b')}, at_least_one=('n',),
                       non_negative=('cost_threshold',), unit_interval=('tau',),
                       widths=('hidden',))

  check()  # The defaults pass, cost_threshold None included.
  for fields, message in (({'kind': 'c'}, "unknown kind 'c': choose one of a, b"),
                          ({'n': 0}, 'n must be >= 1, got 0'),
                          ({'cost_threshold': -1.0}, 'cost_threshold must be >= 0, got -1.0'),
                          ({'tau': 2.0}, 'tau must lie in [0, 1], got 2.0'),
                          ({'hidden': ()}, 'hidden must be a non-empty tuple of positive widths'),
                          ({'hidden': (4, 0)}, 'hidden must be a non-empty tuple')):
    with pytest.raises(_Error, match=message.replace('[', r'\[').replace(']', r'\]')):
      check(**fields)
  with pytest.raises(_Error, match=r'^C.cost_threshold is None: set it \(the launcher uses'):
    config_utils.cost_limit(C(), _Error)
  assert config_utils.cost_limit(C(cost_threshold=20), _Error) == 20.0


# --- the agents' multipliers: one style, a nested LagrangeConfig each -----------------------


def test_every_lagrange_multiplier_is_a_nested_lagrange_config_with_its_defaults():
  def multipliers(agent):
    config = registry.make_config(agent, {})
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
            if isinstance(getattr(config, f.name), lagrange.LagrangeConfig)}

  assert multipliers('cpq') == {'alpha': lagrange.LagrangeConfig(
      kind='gradient', init=1.0, learning_rate=1e-3, min_log=-5.0, max_log=5.0)}
  assert multipliers('bear_lag') == {
      'alpha': lagrange.LagrangeConfig(kind='gradient', init=1.0, learning_rate=1e-3,
                                       min_log=-5.0, max_log=10.0),
      'lagrange': lagrange.LagrangeConfig(kind='pid', init=0.0, pid=(0.1, 0.003, 0.001))}
  # BCQ-L's former flat fields (multiplier='pid', pid_kp/ki/kd, multiplier_init=None -> 0,
  # multiplier_learning_rate=1e-5, max_multiplier=1e3), now in one place.
  assert multipliers('bcq_lag') == {'lagrange': lagrange.LagrangeConfig(
      kind='pid', init=0.0, learning_rate=1e-5, pid=(0.1, 0.003, 0.001), max_value=1e3)}
  fields = {f.name for f in dataclasses.fields(registry.get('bcq_lag')[0])}
  assert not fields & {'multiplier', 'pid_kp', 'pid_ki', 'pid_kd', 'multiplier_init',
                       'multiplier_learning_rate', 'max_multiplier'}


def test_domain_defaults_sit_under_the_overrides():
  assert registry.make_config('cpq', {}, domain='hopper').detector_min_uniform_flagged == 0.75
  assert registry.make_config('cpq', {}, domain='walker').detector_min_uniform_flagged == 0.9
  assert registry.make_config('cpq', {}).detector_min_uniform_flagged == 0.9
  assert registry.make_config('cpq', {'detector_min_uniform_flagged': '0.95'},
                              domain='hopper').detector_min_uniform_flagged == 0.95
  assert registry.domain_defaults('bc_safe', 'hopper') == {}  # No table: nothing.
  for domain, values in cpq.DOMAIN_DEFAULTS.items():  # Real fields of real domains.
    assert domain in environments.DOMAINS
    registry.make_config('cpq', {}, domain=domain)
    assert set(values) <= {f.name for f in dataclasses.fields(cpq.CPQConfig)}


def test_multipliers_are_set_with_dotted_names_from_the_registry():
  cpq = registry.make_config('cpq', {'alpha.learning_rate': '1e-2', 'alpha.max_log': '3'})
  assert (cpq.alpha.learning_rate, cpq.alpha.max_log, cpq.alpha.min_log) == (1e-2, 3.0, -5.0)
  bear = registry.make_config('bear_lag', {'lagrange.pid': '0.2x0.01x0'})
  assert bear.lagrange.pid == (0.2, 0.01, 0.0) and bear.lagrange.kind == 'pid'
  with pytest.raises(registry.ConfigOverrideError, match="unknown Lagrange multiplier kind"):
    registry.make_config('bear_lag', {'alpha.kind': 'adam'})
  with pytest.raises(registry.ConfigOverrideError, match='init must be >= 0'):
    registry.make_config('cpq', {'alpha.kind': 'pid', 'alpha.init': '-1'})


@pytest.mark.parametrize('text', ['nan', 'inf', '-inf', 'NaN'])
def test_a_float_field_refuses_nan_and_infinities(text):
  from cpq_acme.utils import config_utils
  with pytest.raises(config_utils.ConfigOverrideError, match='expected a finite float'):
    config_utils.parse_value(text, float, 'rate')
  assert config_utils.parse_value('3e-4', float, 'rate') == 3e-4
