"""The training layer: the configuration and its one resolution pipeline (:mod:`~dmfd_jax.training.config`),
checkpoints (:mod:`~dmfd_jax.training.checkpoint`, the only Orbax user), logging and the device mesh.
Above agents and data, below the sweeps; re-exports nothing."""
