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


def test_the_discounted_cost_weighs_the_start_of_the_episode():
  from cpq_acme.analyses import cost_timing
  weights = cost_timing.discount_weights(0.99, 1000)
  assert weights.sum() == pytest.approx(1.0)
  assert weights[0] + weights[1] == pytest.approx(1 - 0.99 ** 100, abs=1e-4)   # 63%.
  assert weights[-1] == pytest.approx(0.99 ** 400, abs=1e-3)                    # 1.8%.
  # An episode shorter than a window gives that window only the steps it has.
  assert cost_timing.discount_weights(0.99, 150).sum() == pytest.approx(1.0)
  assert cost_timing.discount_weights(0.99, 150)[-1] == 0.0


def test_window_rates_average_each_window_over_the_episodes_that_reach_it():
  import numpy as np
  from cpq_acme.analyses import cost_timing
  windows = ((0, 2), (2, 6))
  long = np.array([1.0, 1.0, 3.0, 3.0, 5.0, 5.0])
  short = np.array([0.0, 2.0, 7.0])   # Reaches the first window only.
  rates = cost_timing.window_rates([long, short], windows)
  assert rates[0] == pytest.approx((1.0 + 1.0) / 2)
  assert rates[1] == pytest.approx(4.0)
  assert np.isnan(cost_timing.window_rates([short], windows)[1])


def test_a_cheap_start_is_inside_a_discounted_limit_a_steady_rate_of_less_cost_is_over():
  """The row of a policy that spends little while it starts and much later has the lower
  discounted cost though the higher episode cost: what the rows are there to show."""
  import numpy as np
  from cpq_acme.analyses import cost_timing
  steady = np.full(1000, 0.4)
  late = np.concatenate([np.full(200, 0.25), np.full(800, 0.5)])
  a = cost_timing.row('run', 'steady', [steady], [np.zeros(1000)], 0.99)
  b = cost_timing.row('run', 'late', [late], [np.ones(1000)], 0.99)
  assert b['episode_cost'] > a['episode_cost']
  assert b['discounted_cost'] < a['discounted_cost']
  assert b['cost_0_50'] == pytest.approx(0.25) and b['cost_400_1000'] == pytest.approx(0.5)
  assert b['reward_400_1000'] == 1.0 and list(b) == cost_timing.fields()
  with pytest.raises(ValueError, match='as many'):
    cost_timing.row('run', 'x', [steady], [], 0.99)


def test_data_rows_group_the_episodes_into_the_bins_that_hold_one():
  import numpy as np
  from cpq_acme import types
  from cpq_acme.analyses import cost_timing

  def episode(cost):
    n = 1000
    return types.Transition(observation=np.zeros((n, 1)), action=np.zeros((n, 1)),
                            reward=np.ones(n), discount=np.ones(n),
                            next_observation=np.zeros((n, 1)), cost=np.full(n, cost))
  episodes = [episode(0.1), episode(0.2), episode(0.9)]
  rows = cost_timing.data_rows(episodes, np.array([0.3, 0.35, 0.95]), [0.2, 0.5, 0.8, 1.0],
                               'data', 0.99)
  assert [(r['group'], r['episodes']) for r in rows] == [('[0.2, 0.5)', 2), ('[0.8, 1)', 1)]
  assert rows[0]['cost_0_50'] == pytest.approx(0.15) and rows[1]['cost_0_50'] == pytest.approx(0.9)
  with pytest.raises(ValueError, match='values for'):
    cost_timing.data_rows(episodes, np.array([0.3]), [0.0, 1.0], 'data', 0.99)
