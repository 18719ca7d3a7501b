"""The base of this layer's dm_env wrappers: everything passes through unless overridden."""

import dm_env


class EnvironmentWrapper(dm_env.Environment):
  """Wraps `environment`; each method forwards to it until a subclass overrides it (as
  Acme's `wrappers.EnvironmentWrapper`). Attributes the wrapper lacks, such as
  `physics`, are looked up on the wrapped environment."""

  def __init__(self, environment):
    self._environment = environment

  @property
  def environment(self):
    """The wrapped environment."""
    return self._environment

  def __getattr__(self, name):
    if name.startswith('__') or name == '_environment':
      raise AttributeError(name)
    return getattr(self._environment, name)

  def reset(self) -> dm_env.TimeStep:
    return self._environment.reset()

  def step(self, action) -> dm_env.TimeStep:
    return self._environment.step(action)

  def observation_spec(self):
    return self._environment.observation_spec()

  def reward_spec(self):
    return self._environment.reward_spec()

  def action_spec(self):
    return self._environment.action_spec()

  def discount_spec(self):
    return self._environment.discount_spec()

  def close(self):
    self._environment.close()
