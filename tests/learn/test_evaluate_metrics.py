"""Metrics against hand-computed cases; evaluation of a model on a dataset; result JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from softsense.capture.dataset import Dataset
from softsense.errors import LayoutMismatchError
from softsense.learn.data import build_dataset
from softsense.learn.evaluate import (EvaluationResult, evaluate_arrays, evaluate_model, load_result,
                                      save_result, shape_errors)
from softsense.learn.models import make_model
from softsense.learn.spec import rigid_spec
from softsense.shape.metrics import euler_zyx_to_matrix
from test_data_fakes import fake_capture


def _rigid(R, T):
    return np.concatenate([np.asarray(R).reshape(-1, 9), np.asarray(T).reshape(-1, 3)], axis=1)


def test_rigid_errors_hand_computed():
    d = np.deg2rad
    R_true = np.stack([np.eye(3), np.eye(3), euler_zyx_to_matrix(np.array([d(30), 0, 0]))])
    R_pred = np.stack([
        1.2 * euler_zyx_to_matrix(np.array([d(10), 0, 0])),  # scaled: projection removes the scale
        euler_zyx_to_matrix(np.array([0, 0, d(20)])),
        euler_zyx_to_matrix(np.array([d(25), d(-5), 0])),
    ])
    T_true = np.zeros((3, 3))
    T_pred = np.array([[0.003, 0.004, 0.0], [0, 0, 0.001], [0, 0, 0]])
    e = shape_errors("rigid", _rigid(R_pred, T_pred), _rigid(R_true, T_true))
    np.testing.assert_allclose(e["yaw_deg"], [10, 0, 5], atol=1e-9)
    np.testing.assert_allclose(e["pitch_deg"], [0, 0, 5], atol=1e-9)
    np.testing.assert_allclose(e["roll_deg"], [0, 20, 0], atol=1e-9)
    np.testing.assert_allclose(e["geodesic_deg"][:2], [10, 20], atol=1e-9)
    np.testing.assert_allclose(e["translation_mm"], [5, 1, 0], atol=1e-9)
    assert "fit_mm" not in e


def test_rigid_fit_residual():
    R = np.eye(3)[None]
    T = np.array([[0, 0, 0.06]])
    b = np.array([[0.04, 0, 0], [0, 0.04, 0], [-0.04, 0, 0]])
    top = b + T[0]
    top[0, 2] += 0.002  # T1 2 mm off the rigid prediction
    mk = np.concatenate([b, top])[None]
    names = ["joint:B1", "joint:B2", "joint:B3", "joint:T1", "joint:T2", "joint:T3"]
    r = evaluate_arrays(_rigid(R, T), _rigid(R, T), target_type="rigid", robot="joint", markers=mk,
                        marker_names=names)
    np.testing.assert_allclose(r.errors["fit_mm"], [[2, 0, 0]], atol=1e-9)
    assert r.summary["translation_mm"].mean == 0


def test_bezier_errors_hand_computed():
    # bilinear 2x2 patch over the unit square, z = 0; markers at z = 2 mm
    ctrl = np.array([[[0, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0]]], dtype=float)
    uv = np.array([[0.5, 0.5], [0.0, 0.0], [0.25, 1.0]])
    mk = np.stack([uv[:, 0], uv[:, 1], np.full(3, 0.002)], axis=1)[None]
    mk2 = mk.copy()
    mk2[0, 1] = np.nan  # a missing marker
    y_true = ctrl.reshape(1, -1)
    up = ctrl.copy()
    up[..., 2] += 0.001
    y_pred2 = np.concatenate([up.reshape(1, -1)] * 2)
    e = shape_errors("bezier", y_pred2, np.concatenate([y_true] * 2), grid=(2, 2),
                     markers=np.concatenate([mk, mk2]), uv=uv)
    np.testing.assert_allclose(e["surface_mm"][0], [1, 1, 1], atol=1e-9)
    np.testing.assert_allclose(e["fit_mm"][0], [2, 2, 2], atol=1e-9)
    np.testing.assert_allclose(e["pred_vs_fit_mm"][0], [1, 1, 1], atol=1e-9)  # surfaces 1 mm apart
    assert np.isnan(e["pred_vs_fit_mm"][1, 1])
    assert np.isnan(e["surface_mm"][1, 1])
    r = evaluate_arrays(y_pred2, np.concatenate([y_true] * 2), target_type="bezier", robot="membrane",
                        grid=(2, 2), markers=np.concatenate([mk, mk2]), uv=uv)
    assert r.summary["surface_mm"].n == 5 and r.summary["surface_mm"].mean == pytest.approx(1.0)


def test_shape_mismatch_refused():
    with pytest.raises(LayoutMismatchError):
        shape_errors("rigid", np.zeros((2, 12)), np.zeros((2, 11)))


@pytest.fixture(scope="module")
def joint_dataset():
    caps = [fake_capture("joint", duration_s=1.0, seed=s, phase=0.5 * s) for s in range(3)]
    test = [fake_capture("joint", duration_s=1.0, seed=9, phase=0.2, sequence="test")]
    info, eps, _ = build_dataset(caps + test, robot="joint", val_fraction=0.34, seed=0)
    return Dataset(info, tuple(eps), "<memory>")


def test_evaluate_model_and_json_roundtrip(joint_dataset, tmp_path):
    ds = joint_dataset
    tr = ds.arrays("train")
    est = make_model("mvlr").fit(tr.x, tr.y, spec=rigid_spec())
    r = evaluate_model(est, ds, "test")
    assert r.n_frames == len(ds.arrays("test").t) and r.split == "test"
    assert set(r.summary) >= {"yaw_deg", "pitch_deg", "roll_deg", "geodesic_deg", "translation_mm", "fit_mm"}
    assert r.summary["translation_mm"].mean < 5.0  # the fake sensors determine T well
    # per-frame errors agree with a direct computation
    y = est.predict(ds.arrays("test").x)
    np.testing.assert_allclose(r.errors["translation_mm"], 1e3 * np.linalg.norm(y[:, 9:] - r.y_true[:, 9:], axis=1))
    p = save_result(r, tmp_path / "r.json")
    d = json.loads(p.read_text())
    assert d["summary"]["yaw_deg"]["mean"] == pytest.approx(r.summary["yaw_deg"].mean)
    back = load_result(p)
    assert isinstance(back, EvaluationResult)
    np.testing.assert_allclose(back.errors["roll_deg"], r.errors["roll_deg"])
    np.testing.assert_allclose(back.y_pred, r.y_pred)
    np.testing.assert_array_equal(back.markers, r.markers)
    assert (tmp_path / "r.npz").is_file() and "arrays" not in d  # per-frame arrays in the sidecar
    assert list(back.episode) == list(r.episode)


def test_evaluate_channel_subset_and_mismatch(joint_dataset):
    ds = joint_dataset
    tr = ds.arrays("train")
    sub = ("LDR01", "LDR02", "LDR03", "LDR04")
    est = make_model("mvlr").fit(tr.x[..., :4], tr.y, spec=rigid_spec())
    r = evaluate_model(est, ds, "test", channels=sub)
    assert r.channels == sub
    with pytest.raises(LayoutMismatchError):
        evaluate_model(est, ds, "test", channels=("LDR01", "LDR02", "LDR03", "LDR04", "LDR05"))
    # a model that records its channels is checked against the dataset's
    with pytest.raises(LayoutMismatchError, match="channels"):
        evaluate_model((est, {"channels": ["LDR09", "LDR10", "LDR11", "LDR12"]}), ds, "test",
                       channels=sub)


def test_to_dict_is_json_and_roundtrips_nan():
    ctrl = np.zeros((1, 2, 2, 3))
    ctrl[0, :, :, 0] = [[0, 0], [1, 1]]
    ctrl[0, :, :, 1] = [[0, 1], [0, 1]]
    uv = np.array([[0.5, 0.5], [0.0, 0.0]])
    mk = np.array([[[0.5, 0.5, 0.001], [np.nan, np.nan, np.nan]]])
    y = ctrl.reshape(1, -1)
    r = evaluate_arrays(y, y, target_type="bezier", robot="membrane", grid=(2, 2), markers=mk, uv=uv,
                        episode=np.array(["e0"]), t=np.array([0.25]))
    d = r.to_dict()
    text = json.dumps(d, allow_nan=False)  # strict JSON: NaN became null
    back = EvaluationResult.from_dict(json.loads(text))
    np.testing.assert_allclose(back.errors["surface_mm"], [[1.0, np.nan]])
    assert back.summary["surface_mm"].n == 1 and back.grid == (2, 2) and list(back.episode) == ["e0"]
