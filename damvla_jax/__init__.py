"""damvla-jax: DAM-VLA (dynamic action model VLA) in JAX/Flax."""

__version__ = "0.1.0"
