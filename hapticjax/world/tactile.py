"""The taxel model: simulated MJX state -> 16 x 16 pressure image, in JAX.

MJX's TACTILE sensor reads 0 and plugin sensors don't run, so this is ours. Each taxel is a ray cast
(`mjx.ray`) along the pad normal from the pad's top face through its centre; the object's surface lies
`d` below that start, so its indentation of the compliant layer (thickness L, below the rigid pad box)
is pen = (2 h + L) - d. Pressure is the indentation normalised by L and clipped to [0, 1]: a Winkler
(bed-of-springs) layer whose taxels saturate when the layer is fully compressed. Validated against
MuJoCo's native C `tactile` sensor in tests/test_tactile.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hapticjax.world.mjx_import import mjx

from hapticjax.world.params import SimParams


def taxel_offsets(p: SimParams) -> np.ndarray:
    """[T*T, 3] ray origins in the pad frame; row-major (i along pad x, j along pad y)."""
    c = (np.arange(p.taxels) - (p.taxels - 1) / 2.0) * p.pitch
    gx, gy = np.meshgrid(c, c, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, p.pad_half_thickness)], -1)


def pressure_image(m: mjx.Model, d: mjx.Data, pad_body: int, p: SimParams) -> jax.Array:
    """[T, T] pressure in [0, 1] for the pad body's current pose in `d` (kinematics must be current)."""
    rot = d.xmat[pad_body]
    origins = d.xpos[pad_body] + jnp.asarray(taxel_offsets(p), rot.dtype) @ rot.T
    down = -rot[:, 2]
    dist, _ = jax.vmap(lambda o: mjx.ray(m, d, o, down, bodyexclude=pad_body))(origins)
    depth = 2.0 * p.pad_half_thickness + p.skin
    pen = jnp.where(dist >= 0.0, depth - dist, 0.0)
    return jnp.clip(pen / p.skin, 0.0, 1.0).reshape(p.taxels, p.taxels)
