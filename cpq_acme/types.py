"""Core types shared by every layer above the environments."""

from typing import Any, NamedTuple

import jax.numpy as jnp

Params = Any
PRNGKey = jnp.ndarray


class Transition(NamedTuple):
  """One (s, a, r, c, s') transition; every field is batched along axis 0 in batches.

  Attributes:
    observation: s_t, the flat float32 observation.
    action: a_t.
    reward: r_t = r(s_t, a_t).
    cost: c_t = c(s_t, a_t), the torque cost in [0, 1].
    discount: the environment's discount of s_{t+1}: 0 where s_{t+1} is terminal,
      else 1. Learners multiply it by the CMDP's gamma.
    next_observation: s_{t+1}.
  """
  observation: jnp.ndarray
  action: jnp.ndarray
  reward: jnp.ndarray
  cost: jnp.ndarray
  discount: jnp.ndarray
  next_observation: jnp.ndarray


class ClonedBatch(NamedTuple):
  """A training batch with a second batch for behaviour cloning.

  CPQ's warm start clones the actor on a selection of the dataset (the episodes of its
  safe behaviour policy) while its CVAE and critics learn from all of it; a launcher
  zips the two iterators (`cpq_acme.datasets.data.zip_iterators`). Every leaf of both halves is
  batched along axis 0 (and a group's seed axis before it), as in `Transition`.
  """
  data: Transition
  clone: Transition
