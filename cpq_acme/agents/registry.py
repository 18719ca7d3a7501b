"""The offline agents by name, for launchers: name -> config class and builder.

Agents are imported only when asked for, so listing them costs nothing and no agent
imports another. Every builder has the same shape (see `agents/cpq/builder.py`):
`Builder(config, observation_size, action_size)` with `iterator_batch_size`,
`make_learner(iterator, key)`, `make_evaluation_policy()` and `data_selection`.
"""

import importlib
from typing import Any, Dict, Mapping, Optional, Tuple

from cpq_acme import errors
from cpq_acme.utils import config_utils

# name -> (module, config class, builder class, overrides of the config for this name).
_AGENTS: Dict[str, Tuple[str, str, str, Dict[str, Any]]] = {
    'cpq': ('cpq_acme.agents.cpq', 'CPQConfig', 'CPQBuilder', {}),
    'bc_safe': ('cpq_acme.agents.bc', 'BCConfig', 'BCBuilder', {'selection': 'safe'}),
    'bc_all': ('cpq_acme.agents.bc', 'BCConfig', 'BCBuilder', {'selection': 'all'}),
    'bcq_lag': ('cpq_acme.agents.bcq_lag', 'BCQLagConfig', 'BCQLagBuilder', {}),
    'bear_lag': ('cpq_acme.agents.bear_lag', 'BEARLagConfig', 'BEARLagBuilder', {}),
    'cbpl': ('cpq_acme.agents.cbpl', 'CBPLConfig', 'CBPLBuilder', {}),
    'caps': ('cpq_acme.agents.caps', 'CAPSConfig', 'CAPSBuilder', {}),
}
AGENTS = tuple(_AGENTS)

# What is known of each agent beyond its code, for plots, tables, plans and analyses: its
# display name (the paper's), its colour in every panel and figure (tab10 order; BC-Safe, the
# reference, is drawn as a dashed magenta line), its measured speed, and the analyses of a saved
# run that apply to it (`ANALYSES`), and its benchmark (`benchmark_fields`).
# Updates/s of one seed alone, from results/benchmark_learners.md on the faster 2-core machine
# of 2026-12-15..17; launch/experiment.py's --plan and --hours scale it to the speed measured on
# the machine at hand. CBPL's is its ledger group's (hopper, 3 x 100k in 7039 s, 2026-12-18):
# its CVAE phase runs at ~40 updates/s a seed, its best-response and FQE phases at 14-16 a seed
# in the group.
_FACTS: Dict[str, Dict[str, Any]] = {
    # The benchmark measures the policy phase, what costs: no CVAE pre-training unless
    # --phase cvae.
    'cpq': {'display_name': 'CPQ', 'colour': 'C0', 'updates_per_second': 45.0,
            'analyses': ('policy_flags', 'critic_calibration'),
            'benchmark': {'cvae_steps': 0, 'critic_warmup_steps': 0,
                          'ood_threshold_mode': 'fixed', 'cost_threshold': 20.0},
            'benchmark_phases': {'cvae': {'cvae_steps': 10**9}}},
    'bc_safe': {'display_name': 'BC-Safe', 'colour': 'magenta', 'updates_per_second': 600.0,
                'reference': True, 'benchmark': {}},
    'bc_all': {'display_name': 'BC-All', 'colour': 'C1', 'updates_per_second': 600.0,
               'benchmark': {}},
    'bcq_lag': {'display_name': 'BCQ-L', 'colour': 'C2', 'updates_per_second': 25.0,
                'analyses': ('critic_calibration', 'target_bias', 'support_gap'),
                'benchmark': {'cost_threshold': 20.0}},
    'bear_lag': {'display_name': 'BEAR-L', 'colour': 'C3', 'updates_per_second': 22.0,
                 'analyses': ('critic_calibration', 'target_bias', 'support_gap'),
                 'benchmark': {'cost_threshold': 20.0}},
    # CBPL's cost is its best-response (BCQ on r - lambda c) update; FQE rounds cost less.
    'cbpl': {'display_name': 'CBPL', 'colour': 'C4', 'updates_per_second': 36.0,
             'analyses': ('iterate_calibration',),
             'benchmark': {'cvae_steps': 0, 'cost_threshold': 20.0}},
    # CAPS' speed: CPQ's figure above times CAPS / CPQ in updates per CPU-second measured in
    # one sitting (launch/benchmarks/benchmark.py, two runs each on the loaded 2-core AMD EPYC
    # machine of 2026-12-20: 58.8-71.3 against 38.5-38.7, 1.7x; 1.34 GFLOP an update).
    # CAPS adapts to the threshold at test time: one training, evaluated at every l
    # (`make_evaluation_policy(cost_threshold)`).
    'caps': {'display_name': 'CAPS', 'colour': 'C5', 'updates_per_second': 75.0,
             'analyses': ('caps_heads',),
             'benchmark': {'cost_threshold': 20.0}, 'adapts_to_threshold': True},
}
# The analyses of a saved run (cpq_acme.analyses, launch/analyses/) an agent can have:
# policy_flags, where CPQ's detector flags the policy's actions; critic_calibration, a cost
# critic against the costs that followed; iterate_calibration, a mixture of iterates' FQE cost
# values against their costs (critic_calibration.py's other mode); target_bias, where the cost
# targets' next values come from; support_gap, how far the actions are from the data's;
# caps_heads, each of CAPS' heads alone against l and what its weights clone. The
# agent-specific parts of target_bias, support_gap and caps_heads are in the agent's package,
# module `analysis` (`analysis_hooks`).
ANALYSES = ('policy_flags', 'critic_calibration', 'iterate_calibration', 'target_bias',
            'support_gap', 'caps_heads')


class UnknownAgentError(errors.ConfigError):
  """An agent name that is not one of `AGENTS`."""


class AgentNotAvailableError(errors.UserError, ImportError):
  """A registered agent whose package cannot be imported."""


ConfigOverrideError = config_utils.ConfigOverrideError


def check_agent(name: str) -> str:
  if name not in _AGENTS:
    raise UnknownAgentError(f"unknown agent {name!r}: choose one of {', '.join(AGENTS)}")
  return name


def display_name(label: str) -> str:
  """The agent's name in plots and tables ('bcq_lag' -> 'BCQ-L'); any other label as it is."""
  return _FACTS.get(label, {}).get('display_name', label)


def colour(label: str) -> Optional[str]:
  """The agent's colour in every figure (a matplotlib colour), or None for a label of no agent."""
  return _FACTS.get(label, {}).get('colour')


def is_reference(label: str) -> bool:
  """Whether `label` is the reference agent (BC-Safe), drawn as a line at its final figures."""
  return bool(_FACTS.get(label, {}).get('reference', False))


def updates_per_second(name: str) -> float:
  """Measured learner updates/s of one seed of agent `name` alone (provenance: `_FACTS`)."""
  speed = _FACTS.get(check_agent(name), {}).get('updates_per_second')
  if speed is None:
    raise UnknownAgentError(f'agent {name!r} has no measured speed in the registry')
  return speed


def adapts_to_threshold(name: str) -> bool:
  """Whether one training of agent `name` serves every threshold: its builder's
  `make_evaluation_policy(cost_threshold)` acts for any l (CAPS); the others train for one."""
  return bool(_FACTS.get(check_agent(name), {}).get('adapts_to_threshold', False))


def analyses(name: str) -> Tuple[str, ...]:
  """The analyses of a saved run (of `ANALYSES`) that apply to agent `name`."""
  return tuple(_FACTS.get(check_agent(name), {}).get('analyses', ()))


def agents_for(analysis: str) -> Tuple[str, ...]:
  """The agents (in `AGENTS` order) that analysis `analysis` (one of `ANALYSES`) applies to."""
  if analysis not in ANALYSES:
    raise ValueError(f"unknown analysis {analysis!r}: choose one of {', '.join(ANALYSES)}")
  return tuple(name for name in AGENTS if analysis in analyses(name))


def benchmarked() -> Tuple[str, ...]:
  """The agents `launch/benchmarks/benchmark.py` measures (those with benchmark fields)."""
  return tuple(name for name in AGENTS if 'benchmark' in _FACTS.get(name, {}))


def benchmark_fields(name: str, phase: str = 'policy') -> Dict[str, Any]:
  """Config fields fixed for agent `name`'s benchmark (on top of its defaults), for `phase`
  of a learner with phases (CPQ's 'cvae'; 'policy' is every agent's main update)."""
  facts = _FACTS.get(check_agent(name), {})
  if 'benchmark' not in facts:
    raise UnknownAgentError(f"agent {name!r} has no benchmark: choose one of "
                            f"{', '.join(benchmarked())}")
  return {**facts['benchmark'], **facts.get('benchmark_phases', {}).get(phase, {})}


def analysis_hooks(name: str):
  """The module `analysis` of agent `name`'s package: what the analyses need of that agent
  (its `target_bias_parts`, `support_gap_samples`, `support_gap_actor`; CAPS' head
  policies and weights)."""
  module_name = f'{_AGENTS[check_agent(name)][0]}.analysis'
  try:
    return importlib.import_module(module_name)
  except ModuleNotFoundError as e:
    if e.name != module_name:
      raise
    raise AgentNotAvailableError(f'agent {name!r} has no module {module_name}') from None


def get(name: str):
  """(config class, builder class, default overrides) of agent `name`."""
  module_name, config_name, builder_name, overrides = _AGENTS[check_agent(name)]
  try:
    module = importlib.import_module(module_name)
  except ImportError as e:
    raise AgentNotAvailableError(f'agent {name!r} cannot be imported: {e}') from None
  return getattr(module, config_name), getattr(module, builder_name), dict(overrides)


def domain_defaults(name: str, domain: Optional[str]) -> Dict[str, Any]:
  """The agent's defaults for `domain` (its package's `DOMAIN_DEFAULTS`; none: {})."""
  module = importlib.import_module(_AGENTS[check_agent(name)][0])
  return dict(getattr(module, 'DOMAIN_DEFAULTS', {}).get(domain, {}))


def make_config(name: str, overrides: Mapping[str, str], domain: Optional[str] = None,
                **fixed):
  """The agent's config with its registry overrides, its defaults for `domain`, `fixed`
  values, then `overrides` (each later one wins).

  `overrides` maps field names, dotted for nested configs (`alpha.learning_rate`), to
  strings from the command line, parsed to each field's declared type by
  `cpq_acme.utils.config_utils.override`; tuples are written like 256x256.
  """
  config_cls, _, defaults = get(name)
  try:
    config = config_cls(**{**defaults, **domain_defaults(name, domain), **fixed})
  except (TypeError, ValueError) as e:
    raise ConfigOverrideError(f'{config_cls.__name__}: {e}') from None
  return config_utils.override(config, overrides)


def fitted_schedule(name: str, config, num_steps: int,
                    overrides: Mapping[str, str]) -> Dict[str, str]:
  """Overrides that fit the agent's phase schedule to a run of `num_steps` updates.

  Only agents whose config has a schedule of fixed length (CBPL: its CVAE phase and its
  rounds; the package's `scaled_schedule` and `SCHEDULE_FIELDS`) have any. A user who set
  one of those fields in `overrides` keeps their schedule: {} then, as for every other agent.
  """
  module = importlib.import_module(_AGENTS[check_agent(name)][0])
  scale = getattr(module, 'scaled_schedule', None)
  if scale is None or set(getattr(module, 'SCHEDULE_FIELDS', ())) & set(overrides):
    return {}
  return scale(num_steps, config)


def schedule_warning(name: str, config, num_steps: int) -> Optional[str]:
  """Why `config`'s fixed schedule (an agent with `total_updates()`, CBPL) does not fit a run
  of `num_steps` updates, or None where it fits or the agent has none."""
  check_agent(name)
  if not hasattr(config, 'total_updates') or config.total_updates() == num_steps:
    return None
  total = config.total_updates()
  return (f'the {name} schedule is {total} updates but the run is {num_steps}: '
          + ('the run stops inside it' if total > num_steps else
             'the updates after it leave the learner unchanged'))
