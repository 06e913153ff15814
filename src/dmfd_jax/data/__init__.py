"""The data layer: the functional replay buffer (:mod:`~dmfd_jax.data.buffer`) and the one demonstration
dataset format (:mod:`~dmfd_jax.data.demos`). Above the tasks, below training; re-exports nothing."""
