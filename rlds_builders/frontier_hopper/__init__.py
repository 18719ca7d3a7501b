"""The frontier_hopper RLDS dataset (`tfds build rlds_builders/frontier_hopper --config small`)."""
