import numpy as np
import pytest

from frames import enu_to_ned, ned_to_enu


def test_enu_to_ned_axes():
    # east 1, north 2, up 3 -> north 2, east 1, down -3
    np.testing.assert_array_equal(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_round_trip_and_batch():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(ned_to_enu(enu_to_ned(v)), v)
    assert enu_to_ned(v).shape == (50, 3)


def test_map_is_a_proper_rotation():
    # both frames are right-handed, so the map must be a rotation (det +1), not a reflection:
    # 180 degrees about the axis (1, 1, 0)/sqrt(2); applying it twice is the identity
    m = enu_to_ned(np.eye(3))
    assert np.linalg.det(m) == pytest.approx(1.0)
    np.testing.assert_allclose(m @ m.T, np.eye(3))
    np.testing.assert_allclose(m @ m, np.eye(3))
    # east x north = up in ENU; the images satisfy north x east = down in NED
    e, n, u = enu_to_ned([1.0, 0, 0]), enu_to_ned([0, 1.0, 0]), enu_to_ned([0, 0, 1.0])
    np.testing.assert_allclose(np.cross(e, n), u)


def test_rejects_wrong_shape():
    with pytest.raises(ValueError, match="3-vector"):
        enu_to_ned([1.0, 2.0])
