"""The frontier_walker RLDS dataset (`tfds build rlds_builders/frontier_walker --config small`)."""
