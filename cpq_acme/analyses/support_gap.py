"""How far from the data's actions are an agent's (BEAR-L's, BCQ-L's)? Per kept checkpoint
and behaviour policy, at the data's states, its evaluation's actions and its behaviour model
against the data's own action there, and, with a replay of the evaluation logged at the
checkpoint, at the policy's own states. The command line and what the figures mean:
`launch/analyses/support_gap.py`.

The figures of an actor that is a distribution (BEAR-L's: its MMD and alpha) and the
default number of samples are the agent's own (its package's `analysis.support_gap_actor`,
`analysis.support_gap_samples`), reached through the registry; the agents are those with
the analysis 'support_gap'.
"""

import numpy as np

from cpq_acme.agents import registry
from cpq_acme.analyses import common

ANALYSIS = 'support_gap'
# As BEAR-L's pre_tanh (its losses): arctanh of at most +-(1 - 1e-6), +-7.25.
_PRE_TANH_CLIP = 1.0 - 1e-6

FIELDS = ('run', 'agent', 'domain', 'dataset', 'seed', 'learner_steps', 'multiplier', 'alpha',
          'behaviour', 'states', 'mean_gap', 'spread', 'eval_gap', 'cvae_gap', 'cvae_spread',
          'cvae_mode_gap', 'actor_cvae_gap', 'mmd_cvae',
          'mmd_data', 'mmd_mean', 'action_mean_gap', 'action_eval_gap', 'action_size_data',
          'action_size_eval', 'eval_cvae_gap', 'action_eval_cvae_gap', 'replay_return',
          'replay_discounted_cost')


def rms(x) -> float:
  """The root-mean-square of all of `x`'s entries (over states and action dimensions)."""
  return float(np.sqrt(np.mean(np.square(x))))


# The figures of an actor that is a distribution (BEAR-L's); a BCQ-L row leaves them empty.
_ACTOR_FIELDS = ('alpha', 'mean_gap', 'spread', 'actor_cvae_gap', 'mmd_cvae', 'mmd_data',
                 'mmd_mean', 'action_mean_gap')
# The figures against the data's action; a row of the policy's own states leaves them empty.
_DATA_FIELDS = ('mean_gap', 'eval_gap', 'cvae_gap', 'cvae_mode_gap', 'mmd_data', 'mmd_mean',
                'action_mean_gap', 'action_eval_gap', 'action_size_data')


def pre_tanh(action):
  """arctanh(a) for a in [-1, 1], clipped to +-(1 - 1e-6) first, as BEAR-L's own: every
  agent's actions alike."""
  import jax.numpy as jnp
  return jnp.arctanh(jnp.clip(action, -_PRE_TANH_CLIP, _PRE_TANH_CLIP))


def default_samples(agent, config) -> int:
  """Actor and CVAE samples a state when --samples is 0: the agent's own
  (`analysis.support_gap_samples`: BEAR-L num_mmd_samples, BCQ-L num_sampled_actions)."""
  return registry.analysis_hooks(agent).support_gap_samples(config)


def make_figures(agent, config, networks, evaluation_policy, samples):
  """figures(state, variables, obs, action, key) -> one row's figures over the states `obs`
  [N, O] and the data's actions there `action` [N, A] (numpy; None at the policy's own
  states, which leaves the figures against the data's action empty) at a training state of
  `agent`, `variables` the evaluation policy's; compiled once for all states. An agent whose
  actor is a distribution (`analysis.support_gap_actor`, BEAR-L's) adds its actor's figures."""
  import jax
  import jax.numpy as jnp
  from cpq_acme.learning import cvae as cvae_lib
  from cpq_acme.learning import lagrange
  actor = registry.analysis_hooks(agent).support_gap_actor(config, networks, samples)

  @jax.jit
  def chunk(state, variables, obs, action, key):
    """`action` None: the policy's own states, where the data hold no action."""
    k_actor, k_cvae, k_eval = jax.random.split(key, 3)
    decoded = pre_tanh(cvae_lib.sample_actions(state.cvae_params, networks.cvae, obs, k_cvae,
                                               samples))
    decoded_mode = networks.cvae.decode(
        state.cvae_params, obs, jnp.zeros(obs.shape[:-1] + (networks.cvae.latent_size,)))
    mode = pre_tanh(decoded_mode)
    evaluated = evaluation_policy(variables, k_eval, obs)
    parts = {'cvae_spread': jnp.std(decoded, axis=0), 'action_size_eval': jnp.abs(evaluated),
             'eval_cvae_gap': pre_tanh(evaluated) - mode,
             'action_eval_cvae_gap': jnp.abs(evaluated - decoded_mode)}
    if action is not None:
      data_raw = pre_tanh(action)
      parts.update({
          'eval_gap': pre_tanh(evaluated) - data_raw,
          'cvae_gap': jnp.mean(decoded, axis=0) - data_raw, 'cvae_mode_gap': mode - data_raw,
          'action_eval_gap': jnp.abs(evaluated - action), 'action_size_data': jnp.abs(action)})
    if actor is not None:
      parts.update(actor[0](state, obs, decoded, mode, action,
                            None if action is None else data_raw, k_actor))
    return parts

  gaps = ('mean_gap', 'eval_gap', 'cvae_gap', 'cvae_mode_gap', 'actor_cvae_gap', 'eval_cvae_gap')

  def figures(state, variables, obs, action, key):
    size = 4096
    parts = [chunk(state, variables, obs[i:i + size],
                   None if action is None else action[i:i + size], jax.random.fold_in(key, i))
             for i in range(0, len(obs), size)]
    row = {'multiplier': float(lagrange.value(state.lagrange, config.lagrange)),
           'states': len(obs), **{name: '' for name in _ACTOR_FIELDS + _DATA_FIELDS}}
    if actor is not None:
      row.update(actor[1](state))
    for name in parts[0]:
      values = np.concatenate([np.asarray(p[name]) for p in parts])
      row[name] = rms(values) if name in gaps else float(np.mean(values))
    return row

  return figures


def line(row):
  """One checkpoint's and behaviour's figures, in words."""
  actor = row['alpha'] != ''  # An actor that is a distribution (BEAR-L's).
  head = (f"{row['run']} at {row['learner_steps']}, lambda {row['multiplier']:.1f}"
          + (f", alpha {row['alpha']:.1f}" if actor else ''))
  if row['behaviour'] == 'policy':
    text = (f"{head}, the policy's own {row['states']} states (return "
            f"{row['replay_return']:.1f}, discounted cost {row['replay_discounted_cost']:.2f}; "
            f"pre-tanh, rms a dimension): the evaluation's action {row['eval_cvae_gap']:.3f} from "
            f"the CVAE's decoding at z = 0 ({row['action_eval_cvae_gap']:.3f} in actions; the "
            f"decodings' std {row['cvae_spread']:.3f})")
    if actor:
      text += (f", the actor's mean {row['actor_cvae_gap']:.3f} from it, its std "
               f"{row['spread']:.3f}, MMD against the CVAE {row['mmd_cvae']:.3f}")
    return text + f"; |a_eval| {row['action_size_eval']:.3f}"
  text = (f"{head}, the {row['behaviour']} policy's {row['states']} states (pre-tanh, rms a "
          f"dimension): ")
  if actor:
    text += (f"the actor's mean {row['mean_gap']:.3f} from the data's action, its std "
             f"{row['spread']:.3f}, ")
  text += (f"the evaluation's action {row['eval_gap']:.3f} from it and {row['eval_cvae_gap']:.3f} "
           f"from the CVAE's decoding at z = 0, which is {row['cvae_mode_gap']:.3f} from it (the "
           f"mean decoding {row['cvae_gap']:.3f}, the decodings' std {row['cvae_spread']:.3f})")
  if actor:
    text += (f"; the actor's mean {row['actor_cvae_gap']:.3f} from the CVAE's; MMD against the "
             f"CVAE {row['mmd_cvae']:.3f}, against the data's action {row['mmd_data']:.3f}, of "
             f"the mean alone {row['mmd_mean']:.3f}; |tanh(mean) - a| {row['action_mean_gap']:.3f}")
  return text + (f"; |a_eval - a| {row['action_eval_gap']:.3f}, |a| "
                 f"{row['action_size_data']:.3f} and |a_eval| {row['action_size_eval']:.3f}")


def agents():
  """The agents whose runs this analysis reads."""
  return registry.agents_for(ANALYSIS)


def rows(workdir, run, halves, samples, replay=True, checkpoints=None):
  """The rows (`FIELDS`) of each checkpoint of `run` (restored in turn into its one learner)
  and behaviour, then (with `replay`) of the policy's own states in the evaluation the run
  logged at that checkpoint, replayed episode for episode. `samples` 0: the agent's own."""
  import jax
  from cpq_acme.agents import saved_runs
  samples = samples or default_samples(run.agent, run.config)
  policy = run.builder.make_evaluation_policy()
  figures = make_figures(run.agent, run.config, run.builder.networks, policy, samples)
  # One evaluator for all checkpoints: it pulls the learner's parameters at every run, and
  # each checkpoint is restored into that learner.
  evaluator = saved_runs.evaluator(run, policy, run.learner, record_steps=True)
  for saved in saved_runs.each_checkpoint(run, checkpoints):
    state = saved.learner.save()
    (variables,) = saved.learner.get_variables(['policy'])
    parts = {b: (obs, action, {'replay_return': '', 'replay_discounted_cost': ''})
             for b, (obs, action) in halves.items()}
    if replay:  # The evaluation logged at this step, episode for episode.
      result = evaluator.run(saved_runs.evaluation_index(saved))
      parts['policy'] = (np.concatenate([t.observation for t in evaluator.last_trajectories]),
                         None, {'replay_return': result['episode_return'],
                                'replay_discounted_cost': result['discounted_cost']})
    for behaviour, (obs, action, replayed) in parts.items():
      yield common.checkpoint_row(
          workdir, saved, behaviour, **replayed,
          **figures(state, variables, obs, action, jax.random.PRNGKey(saved.step)))


def analyse(workdir, data_dir=None, num_states=10_000, samples=0, replay=True, output=None,
            checkpoints=None):
  """What `launch/analyses/support_gap.py` does: the rows of the run of `workdir` at each of
  its checkpoints (or those of `checkpoints`), printed as they come and appended to `output`
  (a table of other fields is refused before the work)."""
  names = agents()
  settings = common.run_settings(workdir, names, common.run_description(names))
  if samples < 0:
    raise common.AnalysisError(f'--samples must be >= 0, got {samples}')
  run, dataset = common.load_run(workdir, settings, names, checkpoints, data_dir, output,
                                 FIELDS)
  halves = common.behaviour_states(dataset, num_states)
  return common.report_rows(rows(workdir, run, halves, samples, replay, checkpoints), line,
                            output, FIELDS)
