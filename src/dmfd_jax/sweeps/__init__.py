"""The sweeps layer, the library side of the sweep CLIs: methods x seeds (:mod:`~dmfd_jax.sweeps.sweep`), the
paper's ablations (:mod:`~dmfd_jax.sweeps.ablations`), Table I (:mod:`~dmfd_jax.sweeps.table`) and the figures
(:mod:`~dmfd_jax.sweeps.plots`). The top layer of the package; re-exports nothing."""
