"""frontier_hopper: behaviours over the cost-return plane on hopper (see rlds_builders/frontier.py)."""

from rlds_builders import frontier


class Builder(frontier.FrontierBuilder):
  """DatasetBuilder for frontier_hopper; every option is in `frontier.FrontierBuilder`."""

  DOMAIN = 'hopper'
