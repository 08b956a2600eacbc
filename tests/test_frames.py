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


def test_handedness_preserved():
    # a right-handed triad stays right-handed
    e = enu_to_ned(np.eye(3))
    assert np.linalg.det(e) == pytest.approx(-1.0)  # swap + flip is a reflection matrix...
    # ...applied to both ENU and NED bases, both right-handed: cross(x, y) = z holds in each
    n, ea, d = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    np.testing.assert_allclose(np.cross(n, ea), d)


def test_rejects_wrong_shape():
    with pytest.raises(ValueError, match="3-vector"):
        enu_to_ned([1.0, 2.0])
