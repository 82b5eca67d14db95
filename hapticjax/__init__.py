"""hapticjax: learning when to stop in active tactile perception, end to end in JAX/MJX.

`hapticjax.make(objects, grid, **env_options)` returns the environment as a library (hapticjax.api,
docs/api.md). It is imported on first use, so `import hapticjax` itself stays light (no JAX).
"""

__version__ = "0.1.0"

__all__ = ["make"]


def __getattr__(name):
    if name == "make":
        from hapticjax.api import make  # noqa: PLC0415 - lazy: importing hapticjax must not import JAX

        return make
    raise AttributeError(f"module 'hapticjax' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), "make"])
