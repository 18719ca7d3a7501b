"""frontier_cheetah: behaviours over the cost-return plane on cheetah (see rlds_builders/frontier.py)."""

from rlds_builders import frontier


class Builder(frontier.FrontierBuilder):
  """DatasetBuilder for frontier_cheetah; every option is in `frontier.FrontierBuilder`."""

  DOMAIN = 'cheetah'
