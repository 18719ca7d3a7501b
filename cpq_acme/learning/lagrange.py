"""Lagrange multipliers, written once for every constrained learner.

A multiplier enforces a constraint `g <= 0` given a measured violation `g`
(for instance E[Q_c(s, pi(s))] - limit). Two kinds are offered:

* 'gradient': lambda = exp(log_lambda), log_lambda follows Adam on the dual loss
  -lambda * g, i.e. lambda grows while the constraint is violated (g > 0) and
  shrinks otherwise. The classic choice (BCQ-L and the CPQ authors' code).
* 'pid': the PID Lagrangian of Stooke, Achiam and Abbeel (ICML 2020):
  lambda = max(0, Kp * g + I + Kd * max(0, g - g_prev)), I = max(0, I + Ki * g).
  It damps the oscillation of the pure integral (gradient) update.

Everything is a pure function of a `LagrangeState`, so it lives inside jitted steps.
"""

import dataclasses
from typing import NamedTuple, Tuple

import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class LagrangeConfig:
  """How a multiplier is updated.

  Attributes:
    kind: 'gradient' or 'pid'.
    init: initial multiplier value (>= 0; > 0 for 'gradient', which follows log lambda).
    learning_rate: Adam step size on log lambda ('gradient').
    min_log: lower bound of log lambda ('gradient').
    max_log: upper bound of log lambda ('gradient').
    pid: (Kp, Ki, Kd) gains ('pid'); OSRL's BCQ-L uses (0.1, 0.003, 0.001).
    max_value: upper bound of lambda for both kinds.
  """
  kind: str = 'gradient'
  init: float = 1.0
  learning_rate: float = 3e-4
  min_log: float = -10.0
  max_log: float = 10.0
  pid: Tuple[float, float, float] = (0.1, 0.003, 0.001)
  max_value: float = 1e4

  def __post_init__(self):
    if self.kind not in ('gradient', 'pid'):
      raise ValueError(f"unknown Lagrange multiplier kind {self.kind!r}: choose 'gradient' or 'pid'")
    if self.init < 0:
      raise ValueError(f'Lagrange multiplier init must be >= 0, got {self.init}')
    if self.kind == 'gradient' and self.init == 0:
      raise ValueError("Lagrange multiplier init must be > 0 for kind 'gradient' (it follows "
                       'log lambda): set init too, as init=1')


class LagrangeState(NamedTuple):
  log_lambda: jnp.ndarray      # 'gradient': the parameter; 'pid': log of the current value.
  opt_state: optax.OptState
  integral: jnp.ndarray        # 'pid' integral term.
  previous: jnp.ndarray        # 'pid' previous violation.


def _optimizer(config: LagrangeConfig):
  return optax.adam(config.learning_rate)


def init(config: LagrangeConfig) -> LagrangeState:
  log_lambda = jnp.log(jnp.asarray(max(config.init, 1e-8), jnp.float32))
  return LagrangeState(
      log_lambda=log_lambda,
      opt_state=_optimizer(config).init(log_lambda),
      integral=jnp.asarray(config.init if config.kind == 'pid' else 0.0, jnp.float32),
      previous=jnp.zeros((), jnp.float32))


def value(state: LagrangeState, config: LagrangeConfig) -> jnp.ndarray:
  """The current multiplier, lambda >= 0 (no gradient flows into it)."""
  lam = jnp.exp(state.log_lambda)
  if config.kind == 'pid':
    lam = jnp.where(state.log_lambda <= config.min_log, 0.0, lam)
  return jax.lax.stop_gradient(jnp.minimum(lam, config.max_value))


def update(state: LagrangeState, violation: jnp.ndarray, config: LagrangeConfig) -> LagrangeState:
  """One dual step given the measured violation g (the multiplier grows while g > 0)."""
  violation = jax.lax.stop_gradient(jnp.asarray(violation, jnp.float32))
  if config.kind == 'gradient':
    grad = -jnp.exp(state.log_lambda) * violation  # d(-lambda * g) / d log_lambda.
    updates, opt_state = _optimizer(config).update(grad, state.opt_state)
    log_lambda = jnp.clip(optax.apply_updates(state.log_lambda, updates),
                          config.min_log, config.max_log)
    return state._replace(log_lambda=log_lambda, opt_state=opt_state)
  kp, ki, kd = config.pid
  integral = jnp.maximum(0.0, state.integral + ki * violation)
  derivative = jnp.maximum(0.0, violation - state.previous)
  lam = jnp.clip(kp * violation + integral + kd * derivative, 0.0, config.max_value)
  log_lambda = jnp.where(lam > 0, jnp.log(jnp.maximum(lam, 1e-30)), config.min_log)
  return state._replace(log_lambda=jnp.asarray(log_lambda, jnp.float32), integral=integral,
                        previous=violation)
