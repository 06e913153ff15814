"""The training layer: the configuration and its one resolution pipeline (:mod:`~dmfd_jax.training.config`),
what a run is fed (:mod:`~dmfd_jax.training.inputs`: the env and the demos), the pure trainer
(:mod:`~dmfd_jax.training.trainer`), its outer loop (:mod:`~dmfd_jax.training.loop`), checkpoints
(:mod:`~dmfd_jax.training.checkpoint`, the only Orbax user), logging and the device mesh.
Above agents and data, below the sweeps; re-exports nothing."""
