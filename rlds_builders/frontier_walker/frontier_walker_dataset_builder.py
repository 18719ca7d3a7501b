"""frontier_walker: behaviours over the cost-return plane on walker (see rlds_builders/frontier.py)."""

from rlds_builders import frontier


class Builder(frontier.FrontierBuilder):
  """DatasetBuilder for frontier_walker; every option is in `frontier.FrontierBuilder`."""

  DOMAIN = 'walker'
