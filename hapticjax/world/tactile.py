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


def taxel_distances(m: mjx.Model, d: mjx.Data, pad_body: int, p: SimParams, pos=None, rot=None) -> jax.Array:
    """[T*T] distance from each taxel's ray origin to the object along the pad normal (-1: no hit), for
    the pad at (pos, rot), default its pose in `d` (the other geoms' kinematics must be current)."""
    rot = d.xmat[pad_body] if rot is None else rot
    pos = d.xpos[pad_body] if pos is None else pos
    origins = pos + jnp.asarray(taxel_offsets(p), rot.dtype) @ rot.T
    down = -rot[:, 2]
    dist, _ = jax.vmap(lambda o: mjx.ray(m, d, o, down, bodyexclude=pad_body))(origins)
    return dist


def pressure_of_distances(dist: jax.Array, p: SimParams) -> jax.Array:
    """[T, T] pressure in [0, 1] from `taxel_distances` (the Winkler layer of the module docstring)."""
    depth = 2.0 * p.pad_half_thickness + p.skin
    pen = jnp.where(dist >= 0.0, depth - dist, 0.0)
    return jnp.clip(pen / p.skin, 0.0, 1.0).reshape(p.taxels, p.taxels)


def pressure_image(m: mjx.Model, d: mjx.Data, pad_body: int, p: SimParams) -> jax.Array:
    """[T, T] pressure in [0, 1] for the pad body's current pose in `d` (kinematics must be current)."""
    return pressure_of_distances(taxel_distances(m, d, pad_body, p), p)


def shifted_distances(dist0: jax.Array, shift) -> jax.Array:
    """The distances of `dist0` after the pad moved `shift` along its normal without turning: exact for
    a pure translation along the rays (misses stay misses). The mesh glance uses it between ray casts."""
    return jnp.where(dist0 >= 0.0, jnp.maximum(dist0 - shift, 0.0), -1.0)
