"""The one-vector fast paths of common.rotations against the batch (vectorised) formulas."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import InputError
from common.rotations import quat_normalize, quat_to_rotvec, rotvec_to_quat


def _rotvecs() -> np.ndarray:
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(60, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # zero, the small-angle series (< 1e-3 rad), ordinary angles, beyond pi and beyond 2 pi (w < 0 flip)
    angles = np.concatenate([[0.0], np.geomspace(1e-9, 9e-4, 9), rng.uniform(1e-3, 3.1, 30),
                             rng.uniform(3.2, 6.2, 10), rng.uniform(6.4, 12.0, 10)])
    return directions * angles[:, None]


def test_single_rotvec_to_quat_equals_the_batch_formula():
    r = _rotvecs()
    batch = rotvec_to_quat(r)
    single = np.array([rotvec_to_quat(row) for row in r])
    np.testing.assert_allclose(single, batch, rtol=0, atol=1e-15)
    assert np.all(single[:, 3] >= 0.0)


def test_single_quat_to_rotvec_equals_the_batch_formula():
    q = rotvec_to_quat(_rotvecs())
    q[::3] *= -1.0  # the other hemisphere: the same rotation
    q[1::4] *= 2.5  # not unit: normalised first
    batch = quat_to_rotvec(q)
    single = np.array([quat_to_rotvec(row) for row in q])
    np.testing.assert_allclose(single, batch, rtol=0, atol=1e-14)
    assert np.all(np.linalg.norm(single, axis=1) <= np.pi + 1e-12)


def test_single_round_trip_within_pi():
    r = _rotvecs()
    r = r[np.linalg.norm(r, axis=1) < np.pi - 1e-6]
    back = np.array([quat_to_rotvec(rotvec_to_quat(row)) for row in r])
    np.testing.assert_allclose(back, r, rtol=0, atol=1e-12)


def test_single_paths_reject_what_the_batch_path_rejects():
    with pytest.raises(InputError, match="zero quaternion"):
        quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="NaN or Inf"):
        rotvec_to_quat([np.nan, 0.0, 0.0])
    with pytest.raises(InputError, match="shape"):
        quat_to_rotvec([1.0, 0.0, 0.0])
