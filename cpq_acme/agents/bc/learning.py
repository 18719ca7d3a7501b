"""The BC learner: one jitted `lax.scan` of `updates_per_call` supervised updates.

BC needs no randomness once the batches are drawn, so its state holds no PRNG key.
"""

from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cpq_acme.learning import learning_utils
from cpq_acme.learning import networks as core_networks
from cpq_acme import types
from cpq_acme.agents.bc import config as bc_config
from cpq_acme.agents.bc import losses
from cpq_acme.agents.bc import networks as bc_networks

METRICS = ('actor_loss', 'action_mse')


class TrainingState(NamedTuple):
  policy_params: types.Params
  policy_opt: optax.OptState
  steps: jnp.ndarray


def _optimizers(config: bc_config.BCConfig) -> learning_utils.Optimizers:
  return learning_utils.adam_optimizers(actor=config.learning_rate)


def make_update_step(networks: bc_networks.BCNetworks, config: bc_config.BCConfig):
  """The pure update: actor_loss is the MSE ('deterministic') or the NLL ('gaussian')."""
  opts = _optimizers(config)

  def loss_fn(params, batch: types.Transition):
    out = networks.policy.apply(params, batch.observation)
    if networks.kind == 'deterministic':
      mse = losses.mse_loss(out, batch.action)
      return mse, mse
    loss = losses.nll_loss(out, batch.action, config.action_clip)
    return loss, losses.mse_loss(core_networks.tanh_gaussian_mode(out), batch.action)

  def update_step(state: TrainingState, batch: types.Transition):
    params, opt_state, (loss, mse) = learning_utils.gradient_step(
        loss_fn, state.policy_params, state.policy_opt, opts.actor, batch, has_aux=True)
    new_state = state._replace(policy_params=params, policy_opt=opt_state,
                               steps=state.steps + 1)
    return new_state, {'actor_loss': loss, 'action_mse': jax.lax.stop_gradient(mse)}

  return update_step


def init_state(networks: bc_networks.BCNetworks, config: bc_config.BCConfig,
               observation_size: int, action_size: int, key) -> TrainingState:
  """Fresh policy parameters (initialised with `key` itself) and optimiser state."""
  del action_size  # The policy's init reads the observation only.
  params = networks.policy.init(key, jnp.zeros((1, observation_size), jnp.float32))
  return TrainingState(policy_params=params, policy_opt=_optimizers(config).actor.init(params),
                       steps=jnp.zeros((), jnp.int32))


class BCLearner(learning_utils.ScannedLearner):
  """Pulls batches of `updates_per_call * batch_size` transitions, runs them in one call."""

  def __init__(self, networks: bc_networks.BCNetworks, config: bc_config.BCConfig,
               iterator: Iterator[types.Transition], observation_size: int,
               action_size: int, key):
    self._config = config
    super().__init__(
        iterator, config.updates_per_call,
        learning_utils.make_scanned_update(make_update_step(networks, config)),
        learning_utils.jit_init_state(init_state, networks, config, observation_size,
                                      action_size, key))

  def _variables(self):
    return {'policy': lambda: self._state.policy_params}
