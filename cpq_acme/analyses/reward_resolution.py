"""Can a run's reward critic see the return another policy earns? Along the run's own
episodes, the simulator measures what the critic estimates: at branch steps t of its
deterministic policy pi's episode,

- V(s_t), pi's discounted return from t on (the episode itself);
- A(s_t, a'), the other policy's action a' at t and pi after it, less V(s_t): the one-step
  advantage that policy improvement from pi has to see;
- G(s_t), the other policy from t on, less V(s_t): the return at stake;

each a discounted sum over `data.horizon(gamma)` steps (gamma^H < 1%), beside the critic's
Q_r(s_t, pi(s_t)) and Q_r(s_t, a') - Q_r(s_t, pi(s_t)). dm_control episodes are a function
of the seed and the actions (`environments.load`), so a branch replays pi's recorded
actions up to t and is checked to arrive at the same observation. Where |A| is small
against the critic's error, the actor cannot climb towards the other policy however open
its mask is. The command line: `launch/analyses/reward_resolution.py`.

It reads the runs that `policy_flags` reads (a tanh-Gaussian policy and a reward critic
ensemble, `reward_params`), and any run as the other policy (`policy_flags.other_policy`).
"""

from typing import Callable, NamedTuple, Optional, Sequence

import numpy as np

from cpq_acme.analyses import common
from cpq_acme.analyses import policy_flags

# A row of the table `report` appends to (one per pair of runs).
FIELDS = ('run', 'other_run', 'agent', 'domain', 'seed', 'learner_steps', 'episodes', 'stride',
          'horizon', 'branches', 'value', 'q_policy', 'critic_error', 'advantage',
          'advantage_abs', 'advantage_positive', 'critic_advantage', 'critic_advantage_abs',
          'sign_agreement', 'at_stake')

# A policy on one flat observation: obs [O] -> action [A] (numpy).
Actor = Callable[[np.ndarray], np.ndarray]


class Episode(NamedTuple):
  """One episode: observations [T + 1, O] (the first is the reset's), actions [T, A],
  rewards [T]."""
  observation: np.ndarray
  action: np.ndarray
  reward: np.ndarray


def discounted_sum(rewards: np.ndarray, gamma: float) -> float:
  """sum_k gamma^k r_k."""
  return float(np.sum(rewards * gamma ** np.arange(len(rewards))))


def run_episode(make_env: Callable[[], object], actor: Actor,
                prefix: Optional[np.ndarray] = None, steps: Optional[int] = None) -> Episode:
  """An episode of a fresh `make_env()`: the actions of `prefix` [t, A] first, then
  `actor`'s, for `steps` steps in all (default: to the episode's end)."""
  env = make_env()
  timestep = env.reset()
  observations, actions, rewards = [np.asarray(timestep.observation)], [], []
  prefix = np.zeros((0, 1)) if prefix is None else prefix
  while not timestep.last() and (steps is None or len(actions) < steps):
    t = len(actions)
    action = prefix[t] if t < len(prefix) else np.asarray(actor(observations[-1]))
    timestep = env.step(action)
    observations.append(np.asarray(timestep.observation))
    actions.append(action)
    rewards.append(float(timestep.reward['reward']))
  return Episode(np.stack(observations), np.stack(actions), np.asarray(rewards))


class Branch(NamedTuple):
  """The measured values at one branch step (see the module's docstring)."""
  t: int
  value: float            # V(s_t)
  one_step: float         # V of (a' at t, then pi), so A = one_step - value
  other: float            # V of the other policy from t
  q_policy: float         # Q_r(s_t, pi(s_t))
  q_other: float          # Q_r(s_t, a')


def branches(make_env, policy: Actor, other: Actor, q_reward, branch_steps: Sequence[int],
             gamma: float, horizon: int) -> list:
  """`Branch`es of pi's episode of `make_env()` at `branch_steps` (each t <= the episode's
  length - `horizon`).

  Args:
    make_env: a fresh environment, the same episode for the same actions.
    policy, other: pi and the other policy (deterministic).
    q_reward: (obs [O], action [A]) -> float, the critic.
    gamma, horizon: the discount and the steps each value sums.
  """
  episode = run_episode(make_env, policy)
  found = []
  for t in branch_steps:
    if t + horizon > len(episode.reward):
      raise common.AnalysisError(f'branch step {t} + {horizon} passes the episode\'s end '
                                 f'({len(episode.reward)} steps)')
    obs = episode.observation[t]
    a_other = np.asarray(other(obs))
    head = np.concatenate([episode.action[:t], a_other[None]])
    one_step = run_episode(make_env, policy, head, t + horizon)
    if not np.array_equal(one_step.observation[t], obs):
      raise common.AnalysisError('the environment does not replay an episode from its '
                                 'actions; branches cannot be measured')
    switched = run_episode(make_env, other, episode.action[:t], t + horizon)
    found.append(Branch(
        t=t, value=discounted_sum(episode.reward[t:t + horizon], gamma),
        one_step=discounted_sum(one_step.reward[t:], gamma),
        other=discounted_sum(switched.reward[t:], gamma),
        q_policy=float(q_reward(obs, episode.action[t])), q_other=float(q_reward(obs, a_other))))
  return found


def summary(found: Sequence[Branch]) -> dict:
  """The figures of `found` (see `report`)."""
  value = np.array([b.value for b in found])
  q_policy = np.array([b.q_policy for b in found])
  advantage = np.array([b.one_step - b.value for b in found])
  critic_advantage = np.array([b.q_other for b in found]) - q_policy
  moved = advantage != 0
  return {
      'branches': len(found),
      'value': float(np.mean(value)),
      'q_policy': float(np.mean(q_policy)),
      'critic_error': float(np.sqrt(np.mean((q_policy - value) ** 2))),
      'advantage': float(np.mean(advantage)),
      'advantage_abs': float(np.mean(np.abs(advantage))),
      'advantage_positive': float(np.mean(advantage > 0)),
      'critic_advantage': float(np.mean(critic_advantage)),
      'critic_advantage_abs': float(np.mean(np.abs(critic_advantage))),
      'sign_agreement': (float(np.mean(np.sign(advantage[moved]) == np.sign(critic_advantage[moved])))
                         if moved.any() else float('nan')),
      'at_stake': float(np.mean([b.other - b.value for b in found])),
  }


def report(workdir, other_workdir, episodes=3, stride=50, output=None):
  """Prints, for the run of `workdir` at its newest checkpoint, `summary` over `episodes`
  episodes (seeds 10000, 10001, ...) branched every `stride` steps, the other policy that of
  `other_workdir`, and appends it to the table `output` (`FIELDS`; a table of other columns
  is refused before the work); returns the summary."""
  import jax
  import jax.numpy as jnp
  import environments
  from cpq_acme.agents import saved_runs
  from cpq_acme.datasets import data
  from cpq_acme.learning import critics
  from cpq_acme.learning import networks

  names = policy_flags.agents()
  if episodes < 1 or stride < 1:
    raise common.AnalysisError(f'episodes ({episodes}) and stride ({stride}) must be positive')
  common.check_output(output, FIELDS)
  try:
    saved = saved_runs.load(workdir, names, what=common.run_description(names))
  except saved_runs.SavedRunError as e:
    raise common.AnalysisError(str(e)) from None
  other_actions = policy_flags.other_policy(other_workdir, saved.domain)
  state, nets, gamma = saved.learner.save(), saved.builder.networks, saved.config.discount
  mode = jax.jit(lambda o: networks.tanh_gaussian_mode(nets.policy.apply(state.policy_params, o)))
  critic = jax.jit(lambda o, a: critics.ensemble_min(
      nets.reward_critic.apply(state.reward_params, o, a)))
  other_jit = jax.jit(other_actions)
  policy = lambda o: np.asarray(mode(jnp.asarray(o)[None])[0])
  other = lambda o: np.asarray(other_jit(jnp.asarray(o)[None])[0])
  q_reward = lambda o, a: critic(jnp.asarray(o)[None], jnp.asarray(a, jnp.float32)[None])[0]
  horizon = data.horizon(gamma)
  length = saved.config.episode_length
  steps = list(range(0, length - horizon + 1, stride))
  found = []
  for seed in range(episodes):
    make_env = lambda seed=seed: environments.load(saved.domain, seed=10_000 + seed)
    found += branches(make_env, policy, other, q_reward, steps, gamma, horizon)
  figures = summary(found)
  print(f'{workdir} at learner step {saved.step}, against {other_workdir}: {len(found)} branches '
        f'({episodes} episodes, every {stride} steps to {steps[-1]}; each value a discounted '
        f'sum over {horizon} steps)')
  print(f"  pi's value from the branch V {figures['value']:.2f}, its critic's Q_r(s, pi(s)) "
        f"{figures['q_policy']:.2f} (root mean square error {figures['critic_error']:.2f})")
  sign = ('A is 0 at every branch' if np.isnan(figures['sign_agreement'])
          else f"of A's sign at {100 * figures['sign_agreement']:.0f}% of the branches")
  print(f"  one step of the other policy, then pi: advantage A {figures['advantage']:+.3f} "
        f"(mean |A| {figures['advantage_abs']:.3f}, > 0 at {100 * figures['advantage_positive']:.0f}%); "
        f"the critic's Q_r(s, a') - Q_r(s, pi(s)) {figures['critic_advantage']:+.3f} (mean |.| "
        f"{figures['critic_advantage_abs']:.3f}), {sign}")
  print(f"  the other policy from the branch on: {figures['at_stake']:+.2f} against pi's V")
  if output:
    from cpq_acme.utils import loggers  # pylint: disable=g-import-not-at-top
    loggers.append_row(output, FIELDS, {
        'run': workdir, 'other_run': other_workdir, 'agent': saved.agent, 'domain': saved.domain,
        'seed': saved.seed, 'learner_steps': saved.step, 'episodes': episodes, 'stride': stride,
        'horizon': horizon, **figures})
  return figures
