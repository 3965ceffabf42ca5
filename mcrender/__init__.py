"""mcrender: Monte Carlo estimators of light transport, in JAX."""

__version__ = "0.1.0"
