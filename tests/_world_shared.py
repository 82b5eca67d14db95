"""Small real glance tables shared by the world/table tests (built once per test process)."""

from __future__ import annotations

import functools
import tempfile

from hapticjax import table
from hapticjax.world.objects import composite_set

GRID = 7                      # spacing 5 cm: socket centres (+-0.1) are grid indices 1 and 5
SOCKET_CELL = {0: (1, 5), 1: (5, 5), 2: (1, 1), 3: (5, 1)}   # (i along x, j along y)
CACHE = tempfile.mkdtemp(prefix="hapticjax-test-cache-")


@functools.lru_cache(maxsize=None)
def composite_arrays():
    arrays, _, _ = table.load_or_build_arrays(composite_set(), GRID, progress=False, directory=CACHE)
    return arrays
