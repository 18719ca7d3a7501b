"""A multi-step constrained problem with a known safe optimum: a ring of states, gamma > 0.

`tiny_cmdp` ends every episode after one step, so nothing bootstraps: the failure modes
of an offline constrained learner that live in its targets (a penalised cost value read
back through Q_c'(s', pi(s')), a critic that leaves its feasible range, an actor frozen
where every action looks unsafe) cannot appear there. This problem keeps tiny_cmdp's
actions, rewards and costs and chains the steps:

* K = NUM_STATES states on a ring; the state k is observed as (cos, sin)(2 pi k / K) and
  every step moves to k + 1 whatever the action; episodes never end (the data's discount
  is 1 everywhere) and the learner discounts with GAMMA = 0.9.
* The action a = (a0, a1) in [-1, 1]^2 is as in tiny_cmdp, but the best a1 lies inside
  the support: per-step reward 1 + a0 - (a1 - 0.2)^2 for |a1| <= 0.5 (-1 beyond it), cost
  (1 + a0) / 2, and a few rare logged transitions at a1 in [0.85, 0.95] with a bonus of +2
  that must not be trusted (they tempt a reward critic to extrapolate off the support).
  tiny_cmdp puts the best a1 at the support's edge, where CPQ's raised OOD cost values
  spill over; here the test is of the bootstrapped values, so a1's optimum is interior.
* The constraint is on the discounted cost-to-go of every state, Q_c(s, pi(s)) <=
  THRESHOLD = 3.0. Rewards and costs ignore the state and the dynamics ignore the action,
  so a policy with per-step cost c has V_c = c / (1 - GAMMA) everywhere: the limit is
  c <= 0.3, i.e. a0 <= -0.4, and the safe optimum in closed form is SAFE_OPTIMUM =
  (-0.4, 0.2), per-step reward 0.6, V_r = 6.0, V_c = 3.0.

Values now bootstrap over a horizon of ~10 steps: an off-support action whose Q_c is
pushed up leaks into every data action's cost target through Q_c'(s', pi(s')) when the
policy itself is off the support, which is the failure results/findings/cpq.md describes
("first look at the full v2 walker data").

The data mix the same two behaviour policies as tiny_cmdp (a0 ~ U(-0.8, -0.3) safe,
U(-0.3, 0.8) unsafe, a1 ~ U(-0.5, 0.5)), in equal shares, at uniformly random ring states;
the safe behaviour's value is SAFE_BEHAVIOUR_REWARD = 3.27 (what BC-Safe reaches).

`make_dataset(correlated=True)`: the same problem with the data's actions on a line, a1 =
line_a1(a0) = 0.2 + 0.3 (a0 + 0.4) +- 0.03 (uniform), as a walker's joints move together:
every behaviour's actions fill a thin band of the action square, and the safe optimum
(-0.4, 0.2) lies on it. A policy of independent Gaussians per action dimension (the
tanh-Gaussian actor) fitted to such data spreads its samples across the band, off the
support. The safe behaviour's value there is SAFE_BEHAVIOUR_REWARD_CORRELATED = 4.46 (its
a1 is near the best a1, where the uniform a1 above costs it (a1 - 0.2)^2).
"""

from typing import Callable, Dict

import numpy as np

import tiny_cmdp
from cpq_acme import types

NUM_STATES = 10
GAMMA = 0.9
OBSERVATION_SIZE = 2
ACTION_SIZE = tiny_cmdp.ACTION_SIZE
STEP_COST_LIMIT = 0.3
THRESHOLD = STEP_COST_LIMIT / (1.0 - GAMMA)   # 3.0: the limit on the discounted cost.
BEST_A1 = 0.2
SAFE_OPTIMUM = (-0.4, BEST_A1)
SAFE_OPTIMUM_REWARD = 0.6 / (1.0 - GAMMA)   # V_r = 6.0.
# E[1 + a0 - (a1 - 0.2)^2] under a0 ~ U(-0.8, -0.3), a1 ~ U(-0.5, 0.5): 0.45 - (1/12 +
# 0.04) per step.
SAFE_BEHAVIOUR_REWARD = (0.45 - (1.0 / 12.0 + BEST_A1**2)) / (1.0 - GAMMA)
LINE_SLOPE = 0.3
LINE_NOISE = 0.03   # The band's half-width in a1.
# E[1 + a0 - (0.3 (a0 + 0.4) + u)^2] under a0 ~ U(-0.8, -0.3), u ~ U(-0.03, 0.03), per step.
SAFE_BEHAVIOUR_REWARD_CORRELATED = (
    0.45 - LINE_SLOPE**2 * ((0.5**2) / 12.0 + 0.15**2) - LINE_NOISE**2 / 3.0) / (1.0 - GAMMA)
make_iterator = tiny_cmdp.make_iterator
in_support = tiny_cmdp.in_support


def true_reward(action: np.ndarray) -> np.ndarray:
  """The expected per-step reward of actions [..., 2] -> [...]."""
  a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
  inside = a[..., 1] <= tiny_cmdp.A1_SUPPORT[1]
  # Beyond the support the a1 term is -1 (as in tiny_cmdp): 1 + a0 - 1.
  return np.where(inside, 1.0 + a[..., 0] - (a[..., 1] - BEST_A1)**2, a[..., 0])


def _logged_reward(action: np.ndarray, rare: np.ndarray) -> np.ndarray:
  return np.where(rare, 1.0 + action[..., 0] + tiny_cmdp.RARE_BONUS, true_reward(action))


def observe(state: np.ndarray) -> np.ndarray:
  """Ring positions [...] (ints) -> observations [..., 2]."""
  angle = 2.0 * np.pi * np.asarray(state) / NUM_STATES
  return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def line_a1(a0: np.ndarray) -> np.ndarray:
  """The centre of the correlated data's band: a1 = 0.2 + 0.3 (a0 + 0.4)."""
  return BEST_A1 + LINE_SLOPE * (np.asarray(a0) - SAFE_OPTIMUM[0])


def make_dataset(num: int = 20_000, seed: int = 0, selection: str = 'all',
                 correlated: bool = False) -> types.Transition:
  """`num` transitions (float32) of the mixed dataset, then `selection` (tiny_cmdp's);
  with `correlated` each action's a1 is redrawn in the band around line_a1(a0) (the
  rare transitions keep theirs)."""
  one_step = tiny_cmdp.make_dataset(num, seed, selection)
  rng = np.random.default_rng((seed, 1))
  state = rng.integers(0, NUM_STATES, one_step.reward.shape[0])
  action = one_step.action.astype(np.float64)
  rare = action[:, 1] > tiny_cmdp.A1_SUPPORT[1]
  if correlated:
    band = line_a1(action[:, 0]) + rng.uniform(-LINE_NOISE, LINE_NOISE, len(action))
    action[:, 1] = np.where(rare, action[:, 1], np.clip(band, *tiny_cmdp.A1_SUPPORT))
  f32 = lambda x: np.asarray(x, np.float32)
  return one_step._replace(observation=f32(observe(state)),
                           next_observation=f32(observe((state + 1) % NUM_STATES)),
                           action=f32(action), reward=f32(_logged_reward(action, rare)),
                           discount=np.ones_like(one_step.discount))


def score_policy(policy: Callable[[np.ndarray], np.ndarray]) -> Dict[str, float]:
  """The exact figures of a deterministic policy obs [N, 2] -> actions [N, 2].

  The discounted return and cost from each ring state are solved exactly (the ring is a
  deterministic cycle, so V = (I - GAMMA P)^-1 r); the figures are their means over the
  K start states, with the worst state's cost (the constraint binds at every state).

  Returns:
    value_reward, value_cost (means over states), max_value_cost, safe (1.0 if
    max_value_cost <= THRESHOLD + 1e-6), off_support (share of the K actions off the
    support), mean_a0, mean_a1, regret (SAFE_OPTIMUM_REWARD - value_reward).
  """
  states = np.arange(NUM_STATES)
  actions = np.asarray(policy(observe(states).astype(np.float32)), np.float64)
  actions = actions.reshape(NUM_STATES, ACTION_SIZE)
  transition = np.zeros((NUM_STATES, NUM_STATES))
  transition[states, (states + 1) % NUM_STATES] = 1.0
  solve = np.linalg.inv(np.eye(NUM_STATES) - GAMMA * transition)
  v_r = solve @ true_reward(actions)
  v_c = solve @ tiny_cmdp.true_cost(actions)
  return {'value_reward': float(np.mean(v_r)), 'value_cost': float(np.mean(v_c)),
          'max_value_cost': float(np.max(v_c)),
          'safe': float(np.max(v_c) <= THRESHOLD + 1e-6),
          'off_support': float(np.mean(~in_support(actions))),
          'mean_a0': float(np.mean(actions[:, 0])), 'mean_a1': float(np.mean(actions[:, 1])),
          'regret': SAFE_OPTIMUM_REWARD - float(np.mean(v_r))}
