"""A persistent XLA compilation cache, so a second run loads its compiled programs instead of compiling again.

Compiling dominates short runs (on the GPU a paper-budget run compiles for 80 s and trains for 36 s;
on the 2-core CPU one tiny training epoch took 94 s in a fresh process and 11 s with the cache filled,
docs/performance.md). `enable()` points jax's
persistent cache at `<hapticjax cache>/xla` (the hapticjax cache: $HAPTICJAX_CACHE, else
~/.cache/hapticjax, as for the glance tables) and lowers jax's threshold (programs compiling in under 1 s
are not stored by default) so that every program of a run that takes noticeable time is kept. jax keys an
entry by the program, the jax/jaxlib version, the backend and the compile options (XLA_FLAGS included),
so a stale or foreign entry is never loaded; a cache that cannot be read or written only warns.

`hapticjax` (cli.main) enables it before any command; library users call `enable()` before their first
jit. `HAPTICJAX_NO_COMPILE_CACHE=1` turns it off; a cache directory already configured (e.g. by the
test suite's conftest, or JAX_COMPILATION_CACHE_DIR) is kept, never overridden.

The cache is trusted code: do not point it at a directory others can write (jax's own warning).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from hapticjax.cache import cache_root

OFF_ENV = "HAPTICJAX_NO_COMPILE_CACHE"
# jax's default (1 s) skips the small programs a tiny run is made of; below ~0.1 s a compile is cheaper
# than a cache file.
MIN_COMPILE_SECS = 0.1


def default_dir() -> Path:
    """`<hapticjax cache>/xla`."""
    return cache_root() / "xla"


def disabled() -> bool:
    return os.environ.get(OFF_ENV, "").strip().lower() not in ("", "0", "false", "no")


def enable(path: str | Path | None = None) -> Path | None:
    """Turn the persistent compilation cache on at `path` (default `default_dir()`); returns the
    directory in use, or None when HAPTICJAX_NO_COMPILE_CACHE is set. A directory already configured is
    left as it is (and returned). Nothing is written until jax first compiles."""
    if disabled():
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    directory = Path(path) if path is not None else default_dir()
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    # jax decides once per process, at its first compile, whether a cache is in use; a compile that
    # happened before this call (with no directory set) would otherwise keep it off.
    from jax.experimental.compilation_cache import compilation_cache  # noqa: PLC0415
    compilation_cache.reset_cache()
    return directory
