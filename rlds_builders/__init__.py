"""TFDS/RLDS dataset builders: mixed safe/unsafe behaviour datasets per domain.

`rlds_builders.mixed` holds the shared TFDS builder, its configs and the
`build`/`dataset_dir` API; `rlds_builders.rollouts` how the episodes are generated (lock-step
rollouts in worker processes); `rlds_builders.beam` the Apache Beam path.
`rlds_builders/mixed_<domain>/` are the folders `tfds build` takes.
"""
