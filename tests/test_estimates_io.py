"""Estimates files (MCAP with geometry_msgs and TUM) round trips and the covariance
conventions between ROS and GTSAM."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from emfusion.errors import DiveError
from emfusion.geometry import matrix_to_quat, rot_z
from emfusion.io.estimates import (
    PoseEstimates,
    gtsam_cov_to_ros,
    read_estimates,
    ros_cov_to_gtsam,
    write_estimates,
)
from emfusion.io.tum import read_tum, write_tum

T0 = 1_700_000_000_123_456_789  # ns; float64 seconds could not hold this exactly


def make_estimates(label: str, n: int, seed: int, extras: bool) -> PoseEstimates:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    A = rng.normal(size=(n, 6, 6))
    return PoseEstimates(
        t_ns=T0 + np.arange(n, dtype=np.int64) * 50_000_000, position=rng.normal(size=(n, 3)),
        quat_DB=q, cov=A @ np.swapaxes(A, 1, 2), label=label,
        velocity=rng.normal(size=(n, 3)) if extras else None,
        dock_z=rng.normal(size=n) if extras else None,
        valid=np.arange(n) % 4 != 1)


def test_estimates_round_trip(tmp_path: Path) -> None:
    from mcap_ros2.reader import read_ros2_messages

    sets = [make_estimates("smoother", 9, 1, True), make_estimates("baseline", 5, 2, False)]
    path = tmp_path / "est.mcap"
    write_estimates(path, sets)
    for e in sets:
        back = read_estimates(path, f"/emfusion/{e.label}/pose")
        v = e.valid
        assert back.label == e.label and back.valid.all()
        np.testing.assert_array_equal(back.t_ns, e.t_ns[v])
        np.testing.assert_array_equal(back.position, e.position[v])
        np.testing.assert_array_equal(back.quat_DB, e.quat_DB[v])
        np.testing.assert_array_equal(back.cov, e.cov[v])
        if e.velocity is None:
            assert back.velocity is None and back.dock_z is None
        else:
            np.testing.assert_array_equal(back.velocity, e.velocity[v])
            np.testing.assert_array_equal(back.dock_z, e.dock_z[v])
    frames = {m.channel.topic: (m.schema.name, m.ros_msg.header.frame_id)
              for m in read_ros2_messages(str(path))}
    assert frames["/emfusion/smoother/pose"] == (
        "geometry_msgs/msg/PoseWithCovarianceStamped", "dock")
    assert frames["/emfusion/smoother/dock"][0] == "geometry_msgs/msg/PointStamped"
    assert frames["/emfusion/smoother/velocity"][0] == "geometry_msgs/msg/Vector3Stamped"
    with pytest.raises(DiveError, match="/emfusion/smoother/pose"):
        read_estimates(path, "/emfusion/nothing/pose")


def test_covariance_order_hand_made_example() -> None:
    # GTSAM order (rot x, rot y, rot z, x, y, z) with one rot-x / y cross term
    g = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    g[0, 4] = g[4, 0] = 0.5
    ros = gtsam_cov_to_ros(g)
    expect = np.diag([4.0, 5.0, 6.0, 1.0, 2.0, 3.0])
    expect[1, 3] = expect[3, 1] = 0.5  # (y, rot x) in ROS order
    np.testing.assert_array_equal(ros, expect)
    np.testing.assert_array_equal(ros_cov_to_gtsam(ros), g)
    # with the body rotated 90 deg about z, body x is dock y: variances swap x<->y
    R = rot_z(np.pi / 2)
    ros_d = gtsam_cov_to_ros(np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), R)
    np.testing.assert_allclose(ros_d, np.diag([5.0, 4.0, 6.0, 2.0, 1.0, 3.0]), atol=1e-15)
    batch = np.stack([g, 2 * g])
    np.testing.assert_allclose(ros_cov_to_gtsam(gtsam_cov_to_ros(batch, np.stack([R, R.T])),
                                                np.stack([R, R.T])), batch, atol=1e-14)


def test_covariance_rotation_matches_gtsam_retract() -> None:
    """Body-frame GTSAM tangent noise, pushed through Pose3.retract, gives the dock-frame cov."""
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(3)
    R = rot_z(0.7) @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)],
                               [0, np.sin(0.3), np.cos(0.3)]])
    T = gtsam.Pose3(gtsam.Rot3(R), np.array([0.4, -0.2, 1.0]))
    A = rng.normal(size=(6, 6))
    sigma_g = 1e-6 * (A @ A.T + np.eye(6))  # small: first-order regime
    n = 4000
    xi = rng.multivariate_normal(np.zeros(6), sigma_g, size=n)
    d = np.empty((n, 6))
    for k in range(n):
        Tk = T.retract(xi[k])
        d[k, :3] = Tk.translation() - T.translation()
        d[k, 3:] = gtsam.Rot3.Logmap(Tk.rotation().compose(T.rotation().inverse()))
    emp = np.cov(d.T)
    pred = gtsam_cov_to_ros(sigma_g, R)
    # sampling error of a covariance entry: sqrt((s_ii s_jj + s_ij^2) / n); allow 5 sigma
    s = np.sqrt(np.diag(pred))
    tol = 5 * np.sqrt((np.outer(s, s) ** 2 + pred**2) / n)
    assert np.all(np.abs(emp - pred) < tol)
    # and the plain block swap (no rotation) is measurably wrong here
    assert np.any(np.abs(emp - gtsam_cov_to_ros(sigma_g)) > tol)


def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    t = T0 + np.arange(6, dtype=np.int64) * 123_456_789
    p = rng.normal(size=(6, 3))
    q = np.array([matrix_to_quat(rot_z(a)) for a in rng.normal(size=6)])
    path = tmp_path / "traj.tum"
    write_tum(path, t, p, q)
    lines = path.read_text().splitlines()
    assert all(len(line.split(" ")) == 8 for line in lines)
    assert lines[0].startswith("1700000000.123456789 ")
    t2, p2, q2 = read_tum(path)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(q2, q)


@pytest.mark.parametrize("bad,what", [("1.0 2 3 4 5 6 7", "8 space-separated"),
                                      ("1.0 2 3 4 5 6 7 x", "not a number"),
                                      ("1.0 2 3 4 5 6 7 nan", "non-finite"),
                                      ("1.0 2 3 4 5 6 7 8 9", "found 9")])
def test_tum_malformed_line_names_file_and_line(tmp_path: Path, bad: str, what: str) -> None:
    path = tmp_path / "bad.tum"
    path.write_text("# t x y z qx qy qz qw\n1.5 0 0 0 0 0 0 1\n" + bad + "\n")
    with pytest.raises(DiveError, match=re.escape(f"{path}:3:") + ".*" + what):
        read_tum(path)


def test_tum_refuses_non_finite_rows(tmp_path: Path) -> None:
    with pytest.raises(DiveError, match="row 1"):
        write_tum(tmp_path / "x.tum", [1, 2], [[0, 0, 0], [np.nan, 0, 0]], [[0, 0, 0, 1]] * 2)


