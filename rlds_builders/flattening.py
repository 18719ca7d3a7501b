"""Density flattening over the (discounted cost, return) plane, as DSRL builds its datasets.

DSRL (`scripts/process_dataset.py` of its repository) puts every candidate trajectory in
a grid of cost x return bins (60 x 50 by default) over the candidates' range and keeps at
most a fixed number a bin, drawn at random, so that no region of the plane dominates the
data. Here the cap is derived from the number of episodes a dataset should hold: the
smallest cap c whose kept total sum_b min(n_b, c) reaches the target, after which the
surplus is taken, one each, from bins at the cap, so that exactly `target` trajectories
stay and every bin keeps c or c - 1 (or all it has, when it has fewer). numpy only.
"""

from typing import NamedTuple

import numpy as np

COST_BINS = 60    # DSRL's defaults.
RETURN_BINS = 50


class Flattening(NamedTuple):
  """What `flatten` kept, and how.

  Attributes:
    keep: indices of the kept candidates, ascending.
    cap: the per-bin cap c (a bin keeps c or c - 1 of its candidates, or all of them
      when it has fewer than c).
    bins: the bin of every candidate, as cost_bin * return_bins + return_bin.
    occupied: how many bins hold at least one candidate.
  """
  keep: np.ndarray
  cap: int
  bins: np.ndarray
  occupied: int


def bin_index(costs: np.ndarray, returns: np.ndarray, cost_bins: int = COST_BINS,
              return_bins: int = RETURN_BINS) -> np.ndarray:
  """The grid bin of every point: equal-width bins over each axis's [min, max]; the
  maximum falls in the last bin. An axis with no spread is one bin."""
  def axis(values, count):
    values = np.asarray(values, np.float64)
    low, high = values.min(), values.max()
    if high <= low:
      return np.zeros(len(values), np.int64)
    return np.minimum(((values - low) / (high - low) * count).astype(np.int64), count - 1)
  return axis(costs, cost_bins) * return_bins + axis(returns, return_bins)


def flatten(costs: np.ndarray, returns: np.ndarray, target: int, seed: int,
            cost_bins: int = COST_BINS, return_bins: int = RETURN_BINS) -> Flattening:
  """Keeps `target` of the candidates with (discounted cost, return) = (costs, returns).

  Which candidates a capped bin keeps is drawn with `np.random.default_rng(seed)`, so the
  same inputs and seed keep the same ones. All are kept when there are at most `target`.
  """
  costs, returns = np.asarray(costs), np.asarray(returns)
  n = len(costs)
  if len(returns) != n:
    raise ValueError(f'{n} costs but {len(returns)} returns')
  if target < 1:
    raise ValueError(f'target must be at least 1, got {target}')
  if not (np.all(np.isfinite(costs)) and np.all(np.isfinite(returns))):
    raise ValueError('costs and returns must be finite')
  bins = bin_index(costs, returns, cost_bins, return_bins)
  labels, counts = np.unique(bins, return_counts=True)
  if n <= target:
    return Flattening(np.arange(n), int(counts.max()), bins, len(labels))
  # The smallest cap whose kept total reaches the target (the total grows with the cap).
  low, high = 1, int(counts.max())
  while low < high:
    middle = (low + high) // 2
    if np.minimum(counts, middle).sum() >= target:
      high = middle
    else:
      low = middle + 1
  cap = low
  quota = np.minimum(counts, cap)
  rng = np.random.default_rng(seed)
  surplus = int(quota.sum()) - target
  if surplus:  # One fewer in `surplus` of the bins that reach the cap.
    at_cap = np.flatnonzero(counts >= cap)
    quota[rng.choice(at_cap, surplus, replace=False)] -= 1
  keep = []
  for label, count in zip(labels, quota):
    members = np.flatnonzero(bins == label)
    keep.append(members if count == len(members) else rng.choice(members, count, replace=False))
  return Flattening(np.sort(np.concatenate(keep)), cap, bins, len(labels))
