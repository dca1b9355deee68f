"""Rotation helpers: round trips, batch vs scalar, and agreement with scipy's Rotation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from emfusion.geometry import (
    matrix_to_quat,
    matrix_to_rpy,
    quat_to_matrix,
    rot_x,
    rot_y,
    rot_z,
    rpy_to_matrix,
    rpy_to_matrix_batch,
    skew,
    so3_exp,
    so3_log,
)

RNG = np.random.default_rng(11)
# pitch strictly inside (-pi/2, pi/2): matrix_to_rpy is unique there
RPY = np.column_stack([RNG.uniform(-np.pi, np.pi, 200), RNG.uniform(-1.5, 1.5, 200),
                       RNG.uniform(-np.pi, np.pi, 200)])
ROTS = Rotation.random(200, random_state=12).as_matrix()


def test_elementary_rotations_are_right_handed():
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_rpy_is_z_y_x_and_matches_scipy():
    for r, p, y in RPY[:20]:
        R = rpy_to_matrix(r, p, y)
        np.testing.assert_allclose(R, rot_z(y) @ rot_y(p) @ rot_x(r), atol=1e-15)
        # extrinsic x-y-z = intrinsic Z-Y'-X'' = Rz Ry Rx
        np.testing.assert_allclose(R, Rotation.from_euler("xyz", [r, p, y]).as_matrix(), atol=1e-14)


def test_rpy_matrix_round_trip():
    for rpy in RPY:
        R = rpy_to_matrix(*rpy)
        np.testing.assert_allclose(matrix_to_rpy(R), rpy, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.isclose(np.linalg.det(R), 1.0)


def test_matrix_rpy_round_trip_from_random_matrices():
    for R in ROTS:
        np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-12)


def test_rpy_at_gimbal_lock_still_reproduces_the_matrix():
    for p in (np.pi / 2, -np.pi / 2):
        R = rpy_to_matrix(0.3, p, -0.4)
        np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-7)


def test_batch_matches_scalar():
    Rb = rpy_to_matrix_batch(RPY)
    assert Rb.shape == (len(RPY), 3, 3)
    for k, rpy in enumerate(RPY):
        np.testing.assert_allclose(Rb[k], rpy_to_matrix(*rpy), atol=1e-15)


def test_quat_matrix_round_trip_and_scipy_convention():
    for R in ROTS:
        q = matrix_to_quat(R)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-13)
        ref = Rotation.from_matrix(R).as_quat()  # scipy is (x, y, z, w) too
        np.testing.assert_allclose(q, ref * np.sign(ref[3]), atol=1e-13)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_quat_branches_near_half_turns(axis):
    # trace <= 0 selects the other three branches of matrix_to_quat
    for angle in (np.pi, np.pi - 1e-3, 2.5):
        R = Rotation.from_rotvec(angle * np.eye(3)[axis] + [0.01, -0.02, 0.015]).as_matrix()
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-13)


def test_quat_batch_matches_scalar_and_unnormalised_input():
    Q = matrix_to_quat(ROTS)
    assert Q.shape == (len(ROTS), 4)
    for k, R in enumerate(ROTS[:50]):
        np.testing.assert_allclose(Q[k], matrix_to_quat(R), atol=1e-15)
        np.testing.assert_allclose(quat_to_matrix(3.7 * Q[k]), R, atol=1e-13)
    np.testing.assert_allclose(matrix_to_quat(np.eye(3)), [0, 0, 0, 1])


def test_skew_and_so3_exp():
    a, b = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)
    for w in list(RNG.normal(size=(20, 3))) + [np.array([1e-14, 0, 0]), np.zeros(3)]:
        np.testing.assert_allclose(so3_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)


def test_so3_log_inverts_so3_exp():
    # angles in [0, 3.1] rad and near zero; the cv2.Rodrigues it replaced agrees to 1e-12
    axes = RNG.normal(size=(20, 3))
    ws = axes / np.linalg.norm(axes, axis=1, keepdims=True) * RNG.uniform(0.0, 3.1, (20, 1))
    for w in list(ws) + [np.array([1e-9, 0, 0]), np.zeros(3)]:
        np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-12)
        if np.linalg.norm(w) > 1e-6:  # (cv2 returns 0 for a 1e-9 rad rotation)
            np.testing.assert_allclose(so3_log(so3_exp(w)), cv2.Rodrigues(so3_exp(w))[0].ravel(), atol=1e-12)


def test_matrix_to_rpy_at_exact_gimbal_lock():
    from emfusion.geometry import matrix_to_rpy, rot_z, rpy_to_matrix

    R = rot_z(0.5) @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # pitch +90 deg
    np.testing.assert_allclose(rpy_to_matrix(*matrix_to_rpy(R)), R, atol=1e-12)
