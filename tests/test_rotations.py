"""Tests of vlpsa/rotations.py against pinocchio's quaternion conversion."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vlpsa.rotations import quat_wxyz_to_rotation


def test_matches_pinocchio_for_random_unnormalised_quaternions() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=4) * rng.uniform(0.1, 10.0)
        ref = pin.Quaternion(*q)
        ref.normalize()
        rotation = quat_wxyz_to_rotation(q)
        np.testing.assert_allclose(rotation, ref.toRotationMatrix(), atol=1e-12)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0, 0.0], [1.0, np.nan, 0.0, 0.0], [1.0, 0.0, 0.0]])
def test_bad_quaternions_are_refused(bad: list[float]) -> None:
    with pytest.raises(ValueError, match="quaternion"):
        quat_wxyz_to_rotation(np.array(bad))
