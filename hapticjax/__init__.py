"""hapticjax: learning when to stop in active tactile perception, end to end in JAX/MJX."""

__version__ = "0.1.0"
