"""The online (behaviour-policy) training run: lock-step actors, Reverb replay, learner.

One process, three parts that overlap:
- `num_envs` environments are stepped in lock-step (`LockstepEnvironments`); the actor
  makes one batched policy call for all of them, in numpy on the host
  (`behaviour_policy.BehaviourPolicy`, the same inference the dataset builders use), so
  acting never queues behind the learner on the XLA device;
- every step's N transitions go into a Reverb table in one packed write
  (`adders.ReverbTransitionAdder.add_batch`);
- the learner runs `updates_per_call` updates in one jitted call on a batch of
  `updates_per_call * batch_size` transitions that Reverb sampled ahead (tf.data
  prefetch), one update per environment step. Its call is dispatched asynchronously
  *before* the environments step, and the actor's parameters are copied just before that
  dispatch, so the environments step while the learner computes; the actor's policy is
  at most one call (`updates_per_call` updates) behind the learner.

The run checkpoints the learner, its counters and the Reverb table every few minutes, at
a step where every environment has just started an episode, and resumes from the latest
checkpoint. Resuming without the Reverb checkpoint (e.g. from a committed learner
checkpoint on a fresh machine) refills `min_replay` transitions with the current policy
before updates continue.
"""

import dataclasses
import os
import time
from typing import Callable, Dict, Optional

import jax
import numpy as np

from cpq_acme.acting import adders
from cpq_acme.utils import checkpointing
from cpq_acme.acting import environment_loop
from cpq_acme.evaluators import evaluation
from cpq_acme.utils import loggers
from cpq_acme.acting import replay


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
  """Attributes:
    total_steps: environment steps to train for (summed over the environments).
    random_steps: first steps taken with uniform random actions (SAC's warm-up).
    min_replay: transitions in replay before the first update.
    replay_size: capacity of the Reverb table (FIFO).
    eval_every: environment steps between evaluations.
    eval_episodes: deterministic evaluation episodes each time (run side by side).
    checkpoint_minutes: wall-clock minutes between checkpoints.
    seed: seeds the environments, the actor and the learner.
    num_envs: environments stepped in lock-step by the actor. With the learner's
      `updates_per_call` equal to it, one learner call follows every lock-step.
    sampler_streams: Reverb sampling streams interleaved by the learner's iterator.
    n_step: the replay holds n-step transitions (`adders.NStepTransitions`): 1 is plain
      one-step TD; n > 1 carries rewards n steps per backup, which helps where the reward
      is sparse (hopper-hop), at the price of bias from the behaviour policy's actions.
  """
  total_steps: int = 200_000
  random_steps: int = 5_000
  min_replay: int = 5_000
  replay_size: int = 1_000_000
  eval_every: int = 10_000
  eval_episodes: int = 5
  checkpoint_minutes: float = 5.0
  seed: int = 0
  num_envs: int = 10
  sampler_streams: int = 2
  n_step: int = 1

  def __post_init__(self):
    if self.num_envs < 1:
      raise ValueError(f'num_envs must be at least 1, got {self.num_envs}')


def _environment_seed(seed: int, episode: int) -> int:
  """The seed of the environment that starts training episode number `episode`."""
  return seed * 100_003 + episode


def run(builder, make_environment: Callable[[int], object], config: OnlineConfig,
        workdir: str, on_checkpoint: Optional[Callable[[object, Dict], None]] = None,
        progress: bool = True,
        warm_start: Optional[Callable[[object], None]] = None,
        on_step: Optional[Callable[[object, Dict], None]] = None) -> Dict[str, float]:
  """Trains `builder`'s learner online; returns the last evaluation's figures.

  Args:
    builder: makes the learner and policies (e.g. `SACBuilder`): `make_learner`,
      `make_host_policy`, `make_evaluation_policy`, `iterator_batch_size`, `config`.
    make_environment: seed -> dm_env environment with a {'reward','cost'} reward.
    config: the run's schedule.
    workdir: logs (CSV, TensorBoard), checkpoints and the replay checkpoint go here.
    on_checkpoint: called as on_checkpoint(learner, counters) after each checkpoint
      and at the end (e.g. to export the policy).
    progress: show a tqdm progress bar.
    warm_start: called as warm_start(learner) when the run starts fresh (no checkpoint
      in `workdir`), e.g. to start a safe policy from its unsafe twin; a resumed run
      takes its checkpoint instead. Pair it with `random_steps=0`.
    on_step: called as on_step(learner, counters) before every lock-step, e.g. to move a
      torque budget (`environments.BudgetSchedule`) or to export the policy every few
      thousand steps. It runs on the host: keep it cheap, or act only on some steps.
  """
  import reverb
  import tqdm

  os.makedirs(workdir, exist_ok=True)
  ckpt = checkpointing.Checkpointer(os.path.join(workdir, 'checkpoints'))
  restored = ckpt.restore_latest()
  counters = {'env_steps': 0, 'episodes': 0, 'learner_steps': 0, 'evaluations': 0}
  if restored is not None:
    counters.update(restored[2]['counters'])

  layout = replay.TransitionLayout(builder.observation_size, builder.action_size)
  server = replay.make_server(
      builder.observation_size, builder.action_size, config.replay_size,
      min_size=config.min_replay,
      checkpointer=reverb.checkpointers.DefaultCheckpointer(os.path.join(workdir, 'replay')))
  address = f'localhost:{server.port}'
  client = reverb.Client(address)
  iterator = replay.make_dataset_iterator(address, builder.iterator_batch_size, layout,
                                          num_parallel=config.sampler_streams)
  updates_per_call = builder.config.updates_per_call

  key = jax.random.PRNGKey(config.seed)
  k_learner, _ = jax.random.split(key)
  learner = builder.make_learner(iterator, k_learner)
  if restored is not None:
    learner.restore(restored[1])
  elif warm_start is not None:
    warm_start(learner)
  # Updates resume where they were; without the replay checkpoint, after a refill.
  in_replay = client.server_info()[replay.TABLE].current_size
  if restored is not None and in_replay < config.min_replay:
    update_start = counters['env_steps'] + config.min_replay - in_replay
  else:
    update_start = config.min_replay
  updates_base = counters['learner_steps'] if update_start > config.min_replay else 0

  adder = adders.ReverbTransitionAdder(client, replay.TABLE, layout)
  n_step = adders.NStepTransitions(config.num_envs, config.n_step, builder.config.discount)
  make_host_policy = builder.make_host_policy
  rng = np.random.default_rng((config.seed, counters['episodes']))
  discount = builder.config.discount
  evaluator = evaluation.Evaluator(
      make_environment, builder.make_evaluation_policy(), learner,
      num_episodes=config.eval_episodes, discount=discount, seed=config.seed)

  train_log = loggers.make_default_logger(workdir, 'train_episodes', step_key='env_steps')
  eval_log = loggers.make_default_logger(workdir, 'evaluation', step_key='env_steps')
  learner_log = loggers.make_default_logger(workdir, 'learner', step_key='env_steps')
  envs = environment_loop.LockstepEnvironments(
      [make_environment(_environment_seed(config.seed, counters['episodes'] + i))
       for i in range(config.num_envs)], discount)
  bar = tqdm.tqdm(total=config.total_steps, initial=counters['env_steps'], disable=not progress,
                  unit='step', dynamic_ncols=True)
  state = {'metrics': None, 'last_ckpt': time.time(), 'last_eval': counters['env_steps'],
           'summary': {}, 'started': time.time(), 'start_steps': counters['env_steps']}

  def evaluate():
    summary = evaluator.run(counters['evaluations'])
    counters['evaluations'] += 1
    summary['env_steps'] = counters['env_steps']
    summary['learner_steps'] = counters['learner_steps']
    eval_log.write(summary)
    bar.set_postfix(ret=f"{summary['episode_return']:.1f}", cost=f"{summary['episode_cost']:.1f}")
    state['summary'] = summary
    state['last_eval'] = counters['env_steps']

  def save():
    adder.flush()
    client.checkpoint()
    ckpt.save(counters['env_steps'], learner.save(), {'counters': dict(counters)})
    if on_checkpoint is not None:
      on_checkpoint(learner, dict(counters))
    state['last_ckpt'] = time.time()

  def calls_due(env_steps: int) -> int:
    """Learner calls owed after `env_steps` steps: one every `updates_per_call` steps."""
    if env_steps < update_start:
      return updates_base // updates_per_call
    return updates_base // updates_per_call + (env_steps - update_start) // updates_per_call + 1

  (params,) = learner.get_variables(['policy'])
  host_policy = make_host_policy(jax.device_get(params))
  try:
    while counters['env_steps'] < config.total_steps:
      if on_step is not None:
        on_step(learner, counters)
      if counters['env_steps'] < config.random_steps:
        actions = rng.uniform(-1.0, 1.0, (len(envs), builder.action_size)).astype(np.float32)
      else:
        actions = host_policy.sample(envs.observation, rng)
      # Copy the parameters the actor will use next, then dispatch this step's learner
      # calls (asynchronous); the environments step while they run.
      calls = calls_due(counters['env_steps']) - counters['learner_steps'] // updates_per_call
      if calls > 0:
        (params,) = learner.get_variables(['policy'])
        for _ in range(calls):
          state['metrics'] = learner.step()
          counters['learner_steps'] += updates_per_call
      transitions, finished = envs.step(actions)
      adder.add_batch(n_step.add(transitions, envs.last_ended))
      counters['env_steps'] += len(envs)
      bar.update(len(envs))
      if calls > 0:
        host_policy = make_host_policy(jax.device_get(params))
      if not finished:
        continue
      for result in finished:
        counters['episodes'] += 1
        train_log.write({**result, 'env_steps': counters['env_steps']})
      if state['metrics'] is not None:
        metrics = {k: float(v) for k, v in jax.device_get(state['metrics']).items()}
        now = time.time()
        learner_log.write({**metrics, 'env_steps': counters['env_steps'],
                           'learner_steps': counters['learner_steps'],
                           # Since the previous row: the loop's current speed.
                           'env_steps_per_second': (counters['env_steps'] - state['start_steps'])
                                                   / max(now - state['started'], 1e-9)})
        state['started'], state['start_steps'] = now, counters['env_steps']
        if not all(np.isfinite(v) for v in metrics.values()):
          raise FloatingPointError(
              f"non-finite learner metrics at step {counters['env_steps']}: "
              'the last checkpoint is kept; lower the learning rates or check the data')
      if not envs.all_at_episode_start:
        continue
      # Every environment has just restarted: a clean place to evaluate and checkpoint.
      # Restarted environments continue their own random streams; seeds are re-derived
      # from the episode count when a run resumes.
      if counters['env_steps'] - state['last_eval'] >= config.eval_every:
        evaluate()
      if time.time() - state['last_ckpt'] >= 60 * config.checkpoint_minutes:
        save()
    if not state['summary'] or state['last_eval'] != counters['env_steps']:
      evaluate()
    save()
  finally:
    bar.close()
    adder.close()
    envs.close()
    server.stop()
    for log in (train_log, eval_log, learner_log):
      log.close()
  return state['summary']
