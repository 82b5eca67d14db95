"""The JAX taxel model against MuJoCo's native C `tactile` sensor, same pose, same object."""

import mujoco
import numpy as np
import pytest
from hapticjax.world.mjx_import import mjx

from _world_shared import SOCKET_CELL
from hapticjax.world import objects, reference, tactile
from hapticjax.world.params import SimParams

P = SimParams()
# one object per feature, with a socket holding it
CASES = [(0, 3), (1, 0), (0, 0), (0, 2), (2, 3), (1, 3)]  # features 0, 1, 2, 3, 4, 5


def _state_at_table_pose(arrays, k, s):
    m = reference.reference_model(objects.composite_set(), k, P)
    d = mujoco.MjData(m)
    i, j = SOCKET_CELL[s]
    pose = arrays["pose"][k, i, j]
    d.qpos[:7] = pose
    d.mocap_pos[0], d.mocap_quat[0] = pose[:3], pose[3:]
    mujoco.mj_forward(m, d)
    return m, d


def test_cases_cover_all_features():
    assert sorted(objects.COMPOSITE_TABLE_I[k][s] for k, s in CASES) == list(range(6))


def test_plate_mesh_vertices_lie_on_the_skin_surface(composite_g7):
    m, d = _state_at_table_pose(composite_g7, 0, 3)
    skin, mesh, pad = m.geom("skin").id, m.mesh("taxels").id, m.body("pad").id
    v = m.mesh_vert[m.mesh_vertadr[mesh]: m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    local = (d.geom_xpos[skin] + v @ d.geom_xmat[skin].reshape(3, 3).T - d.xpos[pad]) @ d.xmat[pad].reshape(3, 3)
    np.testing.assert_allclose(local[:, 2], -(P.pad_half_thickness + P.skin), atol=1e-9)
    centres = (np.arange(16) - 7.5) * P.pitch
    np.testing.assert_allclose(np.unique(local[:, 0].round(6)), centres.round(6), atol=1e-6)


@pytest.mark.parametrize("k,s", CASES)
def test_jax_taxels_agree_with_native_c_tactile_sensor(k, s, composite_g7):
    """Tolerance: the C sensor reports the vertex's signed-distance depth, ours the depth along the pad
    normal; they agree exactly on flat tops and to first order on curved ones. MuJoCo's box SDF is
    rounded near edges, so on box features the taxels next to an edge are held to a looser bound."""
    m, d = _state_at_table_pose(composite_g7, k, s)
    native = reference.native_tactile_image(m, d, P)
    ours = np.asarray(tactile.pressure_image(mjx.put_model(m), mjx.put_data(m, d), m.body("pad").id, P))
    feature = objects.COMPOSITE_TABLE_I[k][s]
    assert native.sum() > P.threshold / 2 and ours.sum() > P.threshold / 2
    touched_native, touched_ours = native > 0.02, ours > 0.02
    iou = (touched_native & touched_ours).sum() / (touched_native | touched_ours).sum()
    assert iou > 0.85, iou
    diff = np.abs(native - ours)
    if feature in (0, 3):  # boxes: flat tops agree exactly away from the edges
        assert np.median(diff[touched_ours]) < 0.01
        assert diff.max() < 0.2
    else:
        assert diff.max() < 0.05, diff.max()
    # and the table's image at that pose is the taxel model's image there (float32 MJX vs float64 C)
    i, j = SOCKET_CELL[s]
    np.testing.assert_allclose(composite_g7["pressure"][k, i, j], ours, atol=2e-3)
