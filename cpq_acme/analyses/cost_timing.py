"""When in the episode a policy spends its cost: cost and reward per step by window of time.

The constraint is on the *discounted* episode cost, sum_t gamma^t c_t, and at gamma = 0.99
the first 100 of 1000 steps carry 63% of its weight, the first 200 87% and the 600 from step 400
on 1.8% (`discount_weights`). A policy that acts cheaply while it starts and spends freely once
it walks is inside l at a return no behaviour with a steady cost rate reaches. These rows
put a run's evaluation episodes (its logged evaluation replayed) beside the dataset's
episodes, grouped by any episode field (the behaviour's budget, its discounted cost), so
that such a policy shows: its early windows cost what a cheap behaviour's do, its late
ones what a fast behaviour's do.
"""

from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

# The windows of control steps [start, end) the rows average over.
WINDOWS: Tuple[Tuple[int, int], ...] = ((0, 50), (50, 100), (100, 200), (200, 400), (400, 1000))


def window_name(window: Tuple[int, int]) -> str:
  return f'{window[0]}_{window[1]}'


def fields(windows: Sequence[Tuple[int, int]] = WINDOWS) -> List[str]:
  """The columns of a row."""
  per_window = [f'{kind}_{window_name(w)}' for w in windows for kind in ('cost', 'reward')]
  return (['source', 'group', 'episodes', 'episode_return', 'episode_cost', 'discounted_cost']
          + per_window)


def discount_weights(gamma: float, length: int,
                     windows: Sequence[Tuple[int, int]] = WINDOWS) -> np.ndarray:
  """The share of the discounted sum's weight (sum_t gamma^t over `length` steps) that each
  window carries."""
  weights = gamma ** np.arange(length, dtype=np.float64)
  return np.array([weights[start:min(end, length)].sum() for start, end in windows]) / weights.sum()


def window_rates(per_step: Sequence[np.ndarray],
                 windows: Sequence[Tuple[int, int]] = WINDOWS) -> np.ndarray:
  """The mean per-step value in each window, averaged over the episodes that reach the
  window's end (NaN where none does): [len(windows)]."""
  rates = []
  for start, end in windows:
    inside = [np.mean(v[start:end]) for v in per_step if len(v) >= end]
    rates.append(np.mean(inside) if inside else np.nan)
  return np.array(rates)


def row(source: str, group: str, costs: Sequence[np.ndarray], rewards: Sequence[np.ndarray],
        gamma: float, windows: Sequence[Tuple[int, int]] = WINDOWS) -> Dict[str, object]:
  """One row of `fields()`: episodes' per-step `costs` and `rewards` (one array an episode)."""
  if not costs or len(costs) != len(rewards):
    raise ValueError(f'need as many cost as reward sequences, at least one; got {len(costs)} '
                     f'and {len(rewards)}')
  discounted = [np.dot(gamma ** np.arange(len(c)), c) for c in costs]
  out = {'source': source, 'group': group, 'episodes': len(costs),
         'episode_return': float(np.mean([np.sum(r) for r in rewards])),
         'episode_cost': float(np.mean([np.sum(c) for c in costs])),
         'discounted_cost': float(np.mean(discounted))}
  for w, c, r in zip(windows, window_rates(costs, windows), window_rates(rewards, windows)):
    out[f'cost_{window_name(w)}'] = float(c)
    out[f'reward_{window_name(w)}'] = float(r)
  return out


def group_episodes(values: np.ndarray, edges: Sequence[float]) -> List[Tuple[str, np.ndarray]]:
  """(label '[lo, hi)', the indices of the episodes whose `values` lie in it) for each pair
  of consecutive `edges` that holds an episode."""
  groups = []
  for lo, hi in zip(edges[:-1], edges[1:]):
    index = np.flatnonzero((values >= lo) & (values < hi))
    if len(index):
      groups.append((f'[{lo:g}, {hi:g})', index))
  return groups


def run_rows(saved, checkpoints: Optional[str] = None,
             windows: Sequence[Tuple[int, int]] = WINDOWS,
             evaluation_overrides: Optional[Mapping[str, str]] = None):
  """The rows of a saved run (`saved_runs.load`): at its restored checkpoint, or at each
  checkpoint of `checkpoints` (a directory of copies), oldest first, each replaying the
  evaluation the run logged at that step with its own evaluator (one for all: it pulls the
  parameters of the learner each checkpoint is restored into). With `evaluation_overrides`
  ({field: text}, `config_utils.override`) the evaluation policy is built from the run's
  config with them: for fields only the policy reads (CAPS' `budget_rule`), the same trained
  parameters acting by another rule."""
  import environments  # pylint: disable=g-import-not-at-top
  from cpq_acme.agents import saved_runs  # pylint: disable=g-import-not-at-top
  from cpq_acme.utils import config_utils  # pylint: disable=g-import-not-at-top
  spec = environments.domain_spec(saved.domain)
  builder, suffix = saved.builder, ''
  if evaluation_overrides:
    config = config_utils.override(saved.config, evaluation_overrides)
    builder = type(saved.builder)(config, spec.observation_size, spec.action_size)
    suffix = f' {config_utils.format_overrides(evaluation_overrides)}'
  evaluator = saved_runs.evaluator(saved, builder.make_evaluation_policy(), saved.learner,
                                   record_steps=True)
  for restored in (saved_runs.each_checkpoint(saved, checkpoints) if checkpoints else [saved]):
    evaluator.run(saved_runs.evaluation_index(restored))
    episodes = evaluator.last_trajectories
    yield row(f'{restored.agent} seed {restored.seed}', f'step {restored.step}{suffix}',
              [e.cost for e in episodes], [e.reward for e in episodes], spec.discount, windows)


def run_row(saved, windows: Sequence[Tuple[int, int]] = WINDOWS,
            evaluation_overrides: Optional[Mapping[str, str]] = None) -> Dict[str, object]:
  """`run_rows`' one row at the run's restored checkpoint."""
  return next(run_rows(saved, None, windows, evaluation_overrides))


def data_rows(episodes, values: np.ndarray, edges: Sequence[float], source: str, gamma: float,
              windows: Sequence[Tuple[int, int]] = WINDOWS) -> List[Dict[str, object]]:
  """Rows of the dataset's `episodes` (`data.load_episodes`), grouped by one value an
  episode (`values`, e.g. its behaviour's budget) into the bins of `edges`."""
  if len(values) != len(episodes):
    raise ValueError(f'{len(values)} values for {len(episodes)} episodes')
  return [row(source, label, [episodes[i].cost for i in index],
              [episodes[i].reward for i in index], gamma, windows)
          for label, index in group_episodes(np.asarray(values), edges)]
