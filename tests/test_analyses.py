"""The agent facts of the registry and the analyses' reach into the agents (cpq_acme/analyses).

The analyses themselves run end to end on every agent's smoke run (test_local_smoke) and
on bad input (test_launch); here, what they read from the registry.
"""

import glob
import os
import re

import pytest

from cpq_acme.agents import registry

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_agent_has_a_display_name_a_colour_and_a_speed():
  for name in registry.AGENTS:
    assert registry.display_name(name) != name, name
    assert registry.colour(name), name
    assert registry.updates_per_second(name) > 0, name
    assert set(registry.analyses(name)) <= set(registry.ANALYSES), name
  names = [registry.display_name(a) for a in registry.AGENTS]
  assert len(set(names)) == len(names)
  colours = [registry.colour(a) for a in registry.AGENTS]
  assert len(set(colours)) == len(colours)
  assert [a for a in registry.AGENTS if registry.is_reference(a)] == ['bc_safe']


def test_a_label_of_no_agent_keeps_its_name_and_has_no_colour():
  assert registry.display_name('cpq[x=1]') == 'cpq[x=1]'
  assert registry.colour('cpq[x=1]') is None and not registry.is_reference('cpq[x=1]')
  with pytest.raises(registry.UnknownAgentError):
    registry.updates_per_second('nobody')


def test_each_analysis_reads_the_agents_the_registry_names():
  for analysis in registry.ANALYSES:
    agents = registry.agents_for(analysis)
    assert agents, analysis
    assert list(agents) == [a for a in registry.AGENTS if a in agents]  # The registry's order.
  with pytest.raises(ValueError, match='unknown analysis'):
    registry.agents_for('nothing')
  # What critic_calibration.py reads: the two kinds of run, no agent twice.
  assert not (set(registry.agents_for('critic_calibration'))
              & set(registry.agents_for('iterate_calibration')))


@pytest.mark.parametrize('analysis', ['target_bias', 'support_gap'])
def test_the_agents_of_an_analysis_have_its_hooks(analysis):
  for name in registry.agents_for(analysis):
    hooks = registry.analysis_hooks(name)
    if analysis == 'target_bias':
      assert callable(hooks.target_bias_parts), name
    else:
      config = registry.make_config(name, {}, cost_threshold=20.0)
      assert hooks.support_gap_samples(config) >= 1, name
      actor = hooks.support_gap_actor(config, None, 5)  # Built lazily: no networks needed.
      assert actor is None or all(callable(f) for f in actor), name


def test_an_agent_without_hooks_is_a_clear_error():
  with pytest.raises(registry.AgentNotAvailableError, match='has no module'):
    registry.analysis_hooks('bc_safe')


def test_the_benchmarked_agents_and_their_fields():
  assert set(registry.benchmarked()) == set(registry.AGENTS)
  for name in registry.benchmarked():
    registry.make_config(name, {}, **registry.benchmark_fields(name))  # A valid config.
  assert registry.benchmark_fields('cpq', 'cvae')['cvae_steps'] == 10**9
  assert registry.benchmark_fields('bc_safe', 'cvae') == {}


def test_no_analysis_names_an_agent_or_imports_one():
  """The analyses reach agent-specific code through the registry, never by the agent's name."""
  branch = re.compile(r"""agent\s*(==|!=|in|not in)\s*[('"]""")
  agent_import = re.compile(r'cpq_acme\.agents\.(?!registry|saved_runs)\w+|from cpq_acme\.agents '
                            r'import (?!registry|saved_runs)')
  paths = (glob.glob(os.path.join(_ROOT, 'cpq_acme', 'analyses', '*.py'))
           + glob.glob(os.path.join(_ROOT, 'launch', 'analyses', '*.py')))
  assert paths
  for path in paths:
    with open(path) as f:
      for number, line in enumerate(f, 1):
        code = line.split('#')[0]
        assert not branch.search(code), f'{path}:{number}: {line.strip()}'
        assert not agent_import.search(code), f'{path}:{number}: {line.strip()}'
