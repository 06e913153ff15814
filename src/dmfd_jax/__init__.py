"""dmfd_jax: DMfD (Deformable Manipulation from Demonstrations) as a JAX end-to-end RL stack."""

__version__ = "0.1.0"
