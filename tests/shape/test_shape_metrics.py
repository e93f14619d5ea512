"""Error metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from softsense.shape import (bezier_evaluate, euler_zyx_to_matrix, matrix_to_euler_zyx, project_to_so3,
                             rotation_errors_deg, summarize_errors, surface_error_mm, translation_error_mm)


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_euler_zyx_is_intrinsic_zyx_product():
    rng = np.random.default_rng(0)
    for _ in range(50):
        yaw, roll = rng.uniform(-np.pi, np.pi, 2)
        pitch = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
        R = Rz(yaw) @ Ry(pitch) @ Rx(roll)
        assert np.allclose(euler_zyx_to_matrix([yaw, pitch, roll]), R, atol=1e-14)
        assert np.allclose(matrix_to_euler_zyx(R), [yaw, pitch, roll], atol=1e-12)
    # independent parity: scipy's intrinsic "ZYX"
    Rs = Rotation.random(100, random_state=1)
    assert np.allclose(matrix_to_euler_zyx(Rs.as_matrix()), Rs.as_euler("ZYX"), atol=1e-10)
    # gimbal lock: pitch +90 deg, round trip still reproduces the matrix
    R = Rz(0.3) @ Ry(np.pi / 2) @ Rx(0.1)
    a = matrix_to_euler_zyx(R)
    assert a[1] == pytest.approx(np.pi / 2) and a[2] == 0.0
    assert np.allclose(euler_zyx_to_matrix(a), R, atol=1e-9)


def test_rotation_errors_hand_cases():
    deg = np.deg2rad
    R_true = np.stack([np.eye(3), Rz(deg(-179)), Rx(deg(30)), Rz(deg(10)) @ Ry(deg(20)) @ Rx(deg(-5))])
    R_pred = np.stack([Rz(deg(5)), Rz(deg(179)), Rx(deg(33)), Rz(deg(10)) @ Ry(deg(20)) @ Rx(deg(-5))])
    e = rotation_errors_deg(R_pred, R_true)
    assert np.allclose(e.yaw, [5, 2, 0, 0], atol=1e-9)          # wrap-around 179 / -179 -> 2
    assert np.allclose(e.pitch, 0, atol=1e-9)
    assert np.allclose(e.roll, [0, 0, 3, 0], atol=1e-9)
    assert np.allclose(e.geodesic, [5, 2, 3, 0], atol=1e-6)
    # geodesic of a random rotation pair = rotation angle of the relative rotation
    a, b = Rotation.random(2, random_state=3)
    g = rotation_errors_deg(a.as_matrix()[None], b.as_matrix()[None]).geodesic[0]
    assert g == pytest.approx(np.rad2deg((a.inv() * b).magnitude()), abs=1e-9)
    assert rotation_errors_deg(Rz(np.pi)[None], np.eye(3)[None]).geodesic[0] == pytest.approx(180.0)


def test_translation_error_mm():
    e = translation_error_mm(np.array([[0.003, 0.004, 0.0], [1, 1, 1.0]]), np.array([[0, 0, 0], [1, 1, 1.0]]))
    assert np.allclose(e, [5.0, 0.0])


def test_surface_error_mm():
    ctrl = np.zeros((2, 2, 3))
    ctrl[..., 0] = [[0, 0], [1, 1]]
    ctrl[..., 1] = [[0, 1], [0, 1]]          # the plane z = 0 with p(u, v) = (u, v, 0)
    uv = np.array([[0.5, 0.5], [0.25, 1.0], [0.0, 0.0]])
    markers = np.array([[[0.5, 0.5, 0.002], [0.25, 1.003, 0.004], [np.nan, np.nan, np.nan]]])
    e = surface_error_mm(ctrl[None], uv, markers)
    assert e.shape == (1, 3)
    assert np.allclose(e[0, :2], [2.0, 5.0]) and np.isnan(e[0, 2])
    rng = np.random.default_rng(0)
    c = rng.normal(size=(3, 5, 5, 3))
    uv = rng.random((10, 2))
    assert np.allclose(surface_error_mm(c, uv, bezier_evaluate(c, uv)), 0, atol=1e-9)


def test_project_to_so3():
    R = Rotation.random(20, random_state=4).as_matrix()
    assert np.allclose(project_to_so3(R), R, atol=1e-12)
    assert np.allclose(project_to_so3(3.0 * R), R, atol=1e-12)
    rng = np.random.default_rng(5)
    M = R + rng.normal(scale=0.05, size=R.shape)
    P = project_to_so3(M)
    assert np.allclose(np.linalg.det(P), 1.0) and np.allclose(P @ np.swapaxes(P, 1, 2), np.eye(3), atol=1e-12)
    # nearest: no random rotation is closer in Frobenius norm
    Q = Rotation.random(2000, random_state=6).as_matrix()
    for k in range(3):
        dq = Rotation.from_rotvec(rng.normal(scale=0.05, size=(200, 3))).as_matrix() @ P[k]
        assert np.linalg.norm(M[k] - P[k]) <= np.linalg.norm(M[k] - dq, axis=(1, 2)).min()
        assert np.linalg.norm(M[k] - P[k]) <= np.linalg.norm(M[k] - Q, axis=(1, 2)).min()
    # a reflection is projected to a proper rotation, not to itself
    F = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(project_to_so3(F)) == pytest.approx(1.0)


def test_summarize_errors():
    s = summarize_errors(np.array([1.0, 2.0, 3.0, 4.0, np.nan]))
    assert s.n == 4 and s.mean == 2.5 and s.median == 2.5 and s.max == 4.0
    assert s.std == pytest.approx(np.sqrt(1.25))
    assert s.p95 == pytest.approx(3.85)
    e = summarize_errors(np.array([np.nan]))
    assert e.n == 0 and np.isnan(e.mean)
