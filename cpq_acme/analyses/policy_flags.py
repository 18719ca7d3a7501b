"""Where does CPQ's detector flag the policy's own actions? At states of each behaviour
policy's episodes, the share of the data's actions, the policy's deterministic actions and
its samples that the detector flags, the cost critic there, and the two behaviours' state
overlap. The command line and what the lines mean: `launch/analyses/policy_flags.py`.

It reads runs of the agents with the analysis 'policy_flags' (the registry's): a learner
state with an OOD detector (`ood_threshold`, `cvae_params`), a tanh-Gaussian policy and
reward and cost critic ensembles, and a config with `ood_score`, `cvae_decoder_std` and
`mask_threshold()`.
"""

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import common

ANALYSIS = 'policy_flags'


def agents():
  """The agents whose runs this analysis reads."""
  return registry.agents_for(ANALYSIS)


def other_policy(workdir, domain):
  """actions(obs [B, O]) -> [B, A]: the evaluation actions of the run of `workdir` (any
  agent whose evaluation policy is a plain `policy(params, key, obs)` of its 'policy'
  parameters) at its newest checkpoint; a one-line AnalysisError for any other run or a
  run on another domain than `domain`."""
  import jax
  from cpq_acme.acting import policies
  from cpq_acme.agents import saved_runs
  try:
    other = saved_runs.load(workdir, what='a run')
  except saved_runs.SavedRunError as e:
    raise common.AnalysisError(str(e)) from None
  if other.domain != domain:
    raise common.AnalysisError(f'{workdir} is a run on {other.domain}, not {domain}')
  policy = other.builder.make_evaluation_policy()
  if isinstance(policy, (policies.EpisodePolicy, policies.StatefulPolicy)):
    raise common.AnalysisError(
        f'{workdir} is a run of {other.agent}, whose policy keeps a state across the episode; '
        'the other policy must act on the observation alone')
  params = other.learner.get_variables(['policy'])[0]
  key = jax.random.PRNGKey(0)
  return lambda obs: policy(params, key, obs)


def report(workdir, dataset=None, data_dir=None, num_states=20_000, other_workdir=None):
  """Prints the figures of the run of `workdir` at its newest checkpoint, at `num_states`
  states of each behaviour policy's episodes of `dataset` (default: the run's own).

  With `other_workdir` (a run of another agent, e.g. BC-All, `other_policy`): the same
  figures for that run's actions at the same states, read by this run's detector and
  critics, and the share of states where this run's reward critic prefers them to its
  own policy's: does the critic see what the other policy does better?"""
  import jax
  import jax.numpy as jnp
  from cpq_acme.acting import behaviour_policy
  from cpq_acme.learning import critics
  from cpq_acme.learning import cvae
  from cpq_acme.datasets import data
  from cpq_acme.learning import networks
  from cpq_acme.agents import saved_runs
  from rlds_builders import datasets

  names = agents()
  what = common.run_description(names)
  try:
    settings = saved_runs.read_settings(workdir, names, what)
    datasets.parse(dataset or settings['dataset'])   # A bad name before the run loads.
    if other_workdir:
      saved_runs.read_settings(other_workdir, what='a run')  # So is a missing other run.
    saved = saved_runs.load(workdir, names, what=what)
  except (saved_runs.SavedRunError, data.DatasetError, datasets.DatasetConfigError,
          behaviour_policy.PolicyFileError) as e:
    raise common.AnalysisError(str(e)) from None
  # The safe and unsafe episodes: by label (mixed data) or against the run's l (frontier).
  run_data = common.run_dataset(dataset or settings['dataset'], settings['cost_threshold'],
                                data_dir)
  other = other_policy(other_workdir, saved.domain) if other_workdir else None
  config, step, state = saved.config, saved.step, saved.learner.save()
  nets = saved.builder.networks
  d = float(state.ood_threshold)
  threshold = config.mask_threshold()
  print(f'{workdir} at learner step {step}: d = {d:.3g} ({config.ood_score} score), '
        f'mask threshold {threshold:g}')
  q_cost = lambda o, a: critics.ensemble_max(nets.cost_critic.apply(state.cost_params, o, a))
  q_reward = lambda o, a: critics.ensemble_min(nets.reward_critic.apply(state.reward_params, o, a))
  states = {}
  for selection in ('safe', 'unsafe'):
    # The data's own discounted cost-to-go, where the episode's end is far enough
    # (gamma^T' < 1%) not to cut it short.
    horizon = data.horizon(config.discount)
    transitions, reward_to_go, cost_to_go, measurable = data.steps_to_go(
        run_data.episodes(selection), config.discount)
    states[selection] = transitions.observation
    rng = np.random.default_rng(0)
    pick = rng.choice(len(transitions.reward), min(num_states, len(transitions.reward)),
                      replace=False)
    obs, action = jnp.asarray(transitions.observation[pick]), jnp.asarray(transitions.action[pick])
    dist = nets.policy.apply(state.policy_params, obs)
    mode = networks.tanh_gaussian_mode(dist)
    sampled, _ = networks.tanh_gaussian_sample(dist, jax.random.PRNGKey(1))
    share = lambda a: float(jnp.mean(cvae.ood_score(
        nets.cvae, state.cvae_params, obs, a, config.ood_score, config.cvae_decoder_std) >= d))
    print(f'  at the {selection} policy\'s states: flagged {100 * share(action):.1f}% of data '
          f'actions, {100 * share(mode):.1f}% of the policy\'s '
          f'deterministic actions, {100 * share(sampled):.1f}% of its samples; policy std '
          f'{float(jnp.mean(jnp.exp(dist.log_std))):.3f}')
    qc_data, qc_policy = q_cost(obs, action), q_cost(obs, mode)
    known = measurable[pick]
    print(f'    Q_c there: data actions {float(jnp.mean(qc_data)):.1f}, the policy\'s '
          f'{float(jnp.mean(qc_policy)):.1f}; mask safe at '
          f'{100 * float(jnp.mean(qc_policy <= threshold)):.1f}% of the states')
    if other is not None:
      other_action = other(obs)
      qc_other, qr_other, qr_policy = (q_cost(obs, other_action), q_reward(obs, other_action),
                                       q_reward(obs, mode))
      print(f'    the other run\'s actions ({other_workdir}): flagged '
            f'{100 * share(other_action):.1f}%, Q_c {float(jnp.mean(qc_other)):.1f} (mask safe at '
            f'{100 * float(jnp.mean(qc_other <= threshold)):.1f}%), Q_r '
            f'{float(jnp.mean(qr_other)):.2f} against the policy\'s '
            f'{float(jnp.mean(qr_policy)):.2f}, higher at '
            f'{100 * float(jnp.mean(qr_other > qr_policy)):.1f}% of the states; mean '
            f'|a_other - a_policy| {float(jnp.mean(jnp.abs(other_action - mode))):.3f}')
    if known.any():
      qr_data = q_reward(obs[known], action[known])
      print(f'    at the {known.sum()} of them {horizon}+ steps from their end, the data\'s '
            f'actions: Q_c {float(jnp.mean(qc_data[known])):.1f} against their discounted '
            f'cost-to-go {np.mean(cost_to_go[pick][known]):.1f}, Q_r '
            f'{float(jnp.mean(qr_data)):.1f} against their discounted return-to-go '
            f'{np.mean(reward_to_go[pick][known]):.1f}')
  safe_near_unsafe, unsafe_near_safe = data.state_overlap(states['safe'], states['unsafe'])
  print(f'state overlap: {100 * safe_near_unsafe:.1f}% of the safe policy\'s states have an '
        f'unsafe one as nearest neighbour, {100 * unsafe_near_safe:.1f}% the other way '
        f'(one distribution: ~50%)')
