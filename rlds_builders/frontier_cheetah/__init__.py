"""The frontier_cheetah RLDS dataset (`tfds build rlds_builders/frontier_cheetah --config small`)."""
