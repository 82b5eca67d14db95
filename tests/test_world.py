"""The simulated world: features tell apart by touch, empty space feels nothing, and the table agrees
with the abstract representation and with C MuJoCo."""

import numpy as np
import pytest

from _world_shared import GRID, SOCKET_CELL
from hapticjax.world import objects, reference
from hapticjax.world.glance import CONTACT, LIMIT
from hapticjax.world.objects import NUM_FEATURES, ObjectSetError
from hapticjax.world.params import SimParams

P = SimParams()
AXIS = np.linspace(-P.extent, P.extent, GRID)


def feature_glances(arr):
    """{feature: (pressure, pose)} at a socket centre, from the first object holding it."""
    out = {}
    for k, feats in enumerate(objects.COMPOSITE_TABLE_I):
        for s, f in enumerate(feats):
            i, j = SOCKET_CELL[s]
            out.setdefault(f, (arr["pressure"][k, i, j], arr["pose"][k, i, j]))
    return out


def test_table_i_uses_all_six_features():
    assert {f for t in objects.COMPOSITE_TABLE_I for f in t} == set(range(NUM_FEATURES))


def test_each_feature_image_differs_clearly_from_the_others(composite_g7):
    glances = feature_glances(composite_g7)
    for f, (img, pose) in glances.items():
        assert img.max() > 0.05, f"feature {f} feels nothing at its socket centre"
        for g, (other, other_pose) in glances.items():
            if g != f:
                # at least 8 taxel-units apart in L1 (a taxel-unit = one fully pressed taxel)
                assert np.abs(img - other).sum() > 8.0, (f, g)


def test_between_features_nothing_is_felt_and_the_glance_ends_at_the_z_limit(composite_g7):
    arr = composite_g7
    centre = GRID // 2  # (0, 0): 10 cm from every socket
    lowest = P.z_limit + P.skin + P.pad_half_thickness  # pad centre when its skin is at the limit
    for k in range(13):
        assert arr["reason"][k, centre, centre] == LIMIT
        assert arr["pressure"][k, centre, centre].max() == 0.0
        assert arr["pose"][k, centre, centre, 2] == pytest.approx(lowest, abs=1e-3)
    for k, feats in enumerate(objects.COMPOSITE_TABLE_I):
        for s in range(4):
            i, j = SOCKET_CELL[s]
            assert arr["reason"][k, i, j] == CONTACT
            assert arr["pressure"][k, i, j].sum() >= P.threshold
            assert arr["pose"][k, i, j, 2] > lowest + 2e-3  # the lowest feature top is 5 mm above the limit


def test_socket_centre_glances_equal_iff_features_equal(composite_g7):
    """What makes the analytic optimum of Sec. IV-C hold for this world."""
    arr = composite_g7
    feats = objects.COMPOSITE_TABLE_I
    for s in range(4):
        i, j = SOCKET_CELL[s]
        for a in range(13):
            for b in range(13):
                dp = np.abs(arr["pressure"][a, i, j] - arr["pressure"][b, i, j]).max()
                dz = np.abs(arr["pose"][a, i, j] - arr["pose"][b, i, j]).max()
                if feats[a][s] == feats[b][s]:
                    assert dp < 1e-6 and dz < 1e-6, (s, a, b)
                else:
                    assert np.abs(arr["pressure"][a, i, j] - arr["pressure"][b, i, j]).sum() > 5.0, (s, a, b)


def test_pad_never_reaches_the_base_plate(composite_g7):
    """Why the base plate may skip collisions: the pad's rigid bottom stays well above it."""
    pose = composite_g7["pose"]
    assert pose[..., 2].min() - P.pad_half_thickness > 0.01


def test_pose_quaternion_is_unit_and_level(composite_g7):
    pose = composite_g7["pose"]
    np.testing.assert_allclose(np.linalg.norm(pose[..., 3:], axis=-1), 1.0, atol=1e-5)
    assert np.all(np.abs(pose[..., 3]) > 0.99)  # w: the pad stays (nearly) level


@pytest.mark.parametrize("k,i,j", [(0, 5, 1), (1, 1, 5), (0, 1, 5), (0, 1, 1), (2, 5, 1), (1, 5, 1),
                                   (5, 4, 2), (3, 3, 3), (7, 5, 5)])
def test_mjx_slot_glance_matches_c_mujoco_on_the_full_object(k, i, j, composite_g7):
    """The MJX rollout (slot model, one socket instantiated, float32) against plain C MuJoCo stepping
    the full 4-feature object (float64): same stop reason, same height within 0.5 mm, images within 0.1."""
    arr = composite_g7
    img, pose, reason, _ = reference.reference_glance(objects.composite_set(), k, AXIS[i], AXIS[j], P)
    assert reason == arr["reason"][k, i, j]
    assert abs(pose[2] - arr["pose"][k, i, j, 2]) < 5e-4
    np.testing.assert_allclose(pose[:2], arr["pose"][k, i, j, :2], atol=5e-4)
    assert np.abs(img - arr["pressure"][k, i, j]).max() < 0.1


def test_user_object_file_is_validated(tmp_path):
    good = tmp_path / "mine.json"
    good.write_text('[{"name": "a", "features": [0, 1, 2, 3]}, [5, 4, 3, 2]]')
    s = objects.load_object_set(str(good))
    assert s.object_names == ("a", "object1") and s.features == ((0, 1, 2, 3), (5, 4, 3, 2))
    bad = tmp_path / "bad.json"
    bad.write_text('[[0, 1, 2, 3], [0, 1, 9, 3]]')
    with pytest.raises(ObjectSetError, match=r"entry 1 .*feature 9"):
        objects.load_object_set(str(bad))
    bad.write_text('[[0, 1, 2]]')
    with pytest.raises(ObjectSetError, match="entry 0"):
        objects.load_object_set(str(bad))
    with pytest.raises(ObjectSetError, match="unknown object set"):
        objects.load_object_set("nonsense")


def test_ham_primitives_are_told_apart_and_match_c_mujoco(mjx_llvm_level_0):
    """HAM set: the four primitives (mesh prism and cylinders in their inertial frames) at x = 0,
    phi = 0 and tilted, in MJX against C MuJoCo on the full scene. Face contacts agree to float32
    precision; edge contacts (the prism's apex, a tilted cylinder's rim) are sensitive to the float32
    box-mesh collision and may end blocked one step apart, so they get a looser bound."""
    from hapticjax.world.glance import BLOCKED, run_glance_points
    ham = objects.ham_set()
    phis = np.array([0.0, 0.0, 0.0, 0.0, np.pi / 4, -np.pi / 2])
    ks = np.array([0, 1, 2, 3, 3, 1])
    edge = [False, True, False, False, True, True]  # prism apex, cylinder rim, prism's lower edge
    res = run_glance_points(ham, ks, np.zeros(6), phis, P)
    assert np.all(np.isin(res["reason"], (CONTACT, BLOCKED)))
    for a in range(4):
        for b in range(a + 1, 4):
            assert np.abs(res["pressure"][a] - res["pressure"][b]).sum() > 5.0, (a, b)
    # seen from above, the large cylinder is a disc: as wide along pad x as along pad y
    disc = res["pressure"][3] > 0
    assert disc.any(0).sum() == disc.any(1).sum() >= 10
    for n in range(6):
        img, pose, reason, _ = reference.reference_glance(ham, int(ks[n]), 0.0, float(phis[n]), P)
        assert reason in (CONTACT, BLOCKED)
        if edge[n]:  # MJX's float32 convex box-mesh collision vs C's: same place, similar image
            np.testing.assert_allclose(pose[:3], res["pose"][n, :3], atol=1.5e-3)
            assert np.abs(img - res["pressure"][n]).sum() < 0.5 * img.sum()
        else:
            assert reason == res["reason"][n]
            np.testing.assert_allclose(pose[:3], res["pose"][n, :3], atol=1e-4)
            assert np.abs(img - res["pressure"][n]).max() < 0.02
