"""Grid facts of the composite grid-7 table the world/taxel tests read (conftest's composite_g7)."""

from __future__ import annotations

GRID = 7                      # spacing 5 cm: socket centres (+-0.1) are grid indices 1 and 5
SOCKET_CELL = {0: (1, 5), 1: (5, 5), 2: (1, 1), 3: (5, 1)}   # (i along x, j along y)
