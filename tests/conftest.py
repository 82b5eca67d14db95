"""Shared fixtures.

`fixture_table` is a hand-made GlanceTable for UNIT TESTS ONLY (reward arithmetic, masking, log-probs,
shapes): a 7x7 grid where the 3x3 cells around each socket centre show a distinct image per feature and
a z-height per feature, and the centre row/column between sockets shows nothing, so results are known
in closed form. `real_table` is the MJX-built composite table at grid 7
(sockets at grid indices 1 and 5), used by the training and end-to-end tests.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax.world.objects import COMPOSITE_TABLE_I, NUM_FEATURES, SOCKETS

jax.config.update("jax_platforms", "cpu")
# Many tests compile the same programs (a run and its resume, seeds vmapped and one by one): a
# persistent compilation cache for the session turns the repeats into cache hits.
_CACHE = tempfile.mkdtemp(prefix="hapticjax-xla-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

FIXTURE_GRID = 7
SOCKET_INDEX = {-0.1: 1, 0.1: 5}   # grid index of a socket coordinate on the 7-grid over [-0.15, 0.15]


def feature_image(f: int) -> np.ndarray:
    """A distinct 16x16 image per feature: a filled band whose rows encode the feature index."""
    img = np.zeros((16, 16), np.float32)
    img[2 * f: 2 * f + 3, :] = 1.0
    img[:, 15 - f] = 0.5
    return img


def make_fixture_table(features=COMPOSITE_TABLE_I, grid: int = FIXTURE_GRID):
    from hapticjax.table import GlanceTable
    k = len(features)
    pressure = np.zeros((k, grid, grid, 16, 16), np.float32)
    pose = np.zeros((k, grid, grid, 7), np.float32)
    axis = np.linspace(-0.15, 0.15, grid)
    pose[..., 0] = axis[None, :, None]
    pose[..., 1] = axis[None, None, :]
    pose[..., 2] = 0.01
    pose[..., 3] = 1.0
    for obj, feats in enumerate(features):
        for s, (sx, sy) in enumerate(SOCKETS):
            i, j = SOCKET_INDEX[sx], SOCKET_INDEX[sy]
            pressure[obj, i - 1:i + 2, j - 1:j + 2] = feature_image(feats[s])
            pose[obj, i - 1:i + 2, j - 1:j + 2, 2] = 0.02 + 0.005 * feats[s]
    return GlanceTable(pressure=jnp.asarray(pressure), pose=jnp.asarray(pose),
                       lo=jnp.array([-0.15, -0.15], jnp.float32), hi=jnp.array([0.15, 0.15], jnp.float32),
                       object_names=tuple(f"object{k}" for k in range(k)), param_names=("x", "y"),
                       features=tuple(tuple(f) for f in features))


def socket_action(s: int) -> jnp.ndarray:
    """The glance action in [-1, 1]^2 at the centre of socket s."""
    return jnp.asarray(SOCKETS[s], jnp.float32) / 0.15


@pytest.fixture(scope="session")
def fixture_table():
    assert NUM_FEATURES == 6
    return make_fixture_table()


@pytest.fixture(scope="session")
def real_table():
    from hapticjax.table import load_or_build_table
    return load_or_build_table("composite", grid=7, progress=False)
