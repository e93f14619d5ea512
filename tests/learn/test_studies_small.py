"""Studies on small fake datasets: table shapes, orderings that must hold, files written."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from softsense.capture.dataset import Dataset
from softsense.errors import ConfigError, LayoutMismatchError
from softsense.learn.data import build_dataset, thin_indices
from softsense.learn.studies import (fit_on_dataset, study_grid, study_ldrs, study_models, study_transfer,
                                     write_study)
from test_data_fakes import fake_capture

torch.set_num_threads(1)

GAIN = np.random.default_rng(7).uniform(0.7, 1.3, size=12)
OFFSET = np.random.default_rng(8).uniform(-40, 40, size=12)


def _ds(kind, n=3, dur=1.5, grid=(5, 5), **kw):
    caps = [fake_capture(kind, duration_s=dur, seed=s, phase=0.7 * s, **kw) for s in range(n)]
    test = [fake_capture(kind, duration_s=dur, seed=50, phase=0.35, sequence="test", **kw)]
    info, eps, _ = build_dataset(caps + test, robot=kind, grid=grid, val_fraction=0.34, seed=0)
    return Dataset(info, tuple(eps), f"<{kind}>")


@pytest.fixture(scope="module")
def joint_ds():
    return _ds("joint")


@pytest.fixture(scope="module")
def membrane_ds():
    return _ds("membrane")


def test_fit_on_dataset_uses_training_split_statistics(joint_ds):
    tm = fit_on_dataset(joint_ds, "mvlr")
    x = joint_ds.arrays("train").x
    np.testing.assert_allclose(tm.estimator.input_mean_, x.reshape(-1, 12).mean(0), rtol=1e-5)
    assert tm.info["channels"] == list(joint_ds.info.channels)
    assert tm.info["training"]["n_train"] == x.shape[0]
    sub = fit_on_dataset(joint_ds, "mvlr", channels=("LDR03", "LDR01"), max_train=50)
    assert sub.estimator.n_channels_ == 2 and sub.info["training"]["n_train"] == 50
    ti = thin_indices(x.shape[0], 50)
    np.testing.assert_allclose(sub.estimator.input_mean_, x[ti][..., [2, 0]].reshape(-1, 2).mean(0), rtol=1e-5)
    assert sub.info["channels"] == ["LDR03", "LDR01"]


def test_study_models_table(joint_ds, membrane_ds, tmp_path):
    st = study_models([joint_ds, membrane_ds], models=("mvlr", "fnn"), epochs=3, max_train=300)
    assert [(r["robot"], r["model"]) for r in st.rows] == [("joint", "mvlr"), ("joint", "fnn"),
                                                          ("membrane", "mvlr"), ("membrane", "fnn")]
    assert "yaw_deg mean" in st.rows[0] and "surface_mm mean" in st.rows[2]
    p = write_study(st, tmp_path / "models")
    assert (tmp_path / "models" / "models.png").is_file()
    assert (tmp_path / "models" / "report" / "report.md").is_file()
    d = json.loads((tmp_path / "models" / "study.json").read_text())
    assert len(d["rows"]) == 4 and d["provenance"]["seed"] == 0
    assert "models.png" in p.read_text()


def test_study_ldrs_fewer_sensors_worse(joint_ds):
    st = study_ldrs([joint_ds], model_type="mvlr")
    by = {r["sensors"]: r for r in st.rows}
    assert list(by) == ["1 LDR in 1 bellows", "4 LDRs in 1 bellows", "4 LDRs in 3 bellows"]
    assert by["1 LDR in 1 bellows"]["n_channels"] == 1
    # six shape parameters cannot be read from one sensor: all 12 must do better
    assert by["4 LDRs in 3 bellows"]["geodesic_deg mean"] < by["1 LDR in 1 bellows"]["geodesic_deg mean"]
    assert by["4 LDRs in 3 bellows"]["translation_mm mean"] < by["1 LDR in 1 bellows"]["translation_mm mean"]


def test_study_ldrs_refuses_missing_channels(joint_ds):
    with pytest.raises(LayoutMismatchError):
        study_ldrs([joint_ds], model_type="mvlr", subsets={"joint": {"x": ("LDR13",)}})


def test_study_grid_fit_error_decreases(tmp_path):
    caps = [fake_capture("membrane", duration_s=1.0, seed=s, phase=0.7 * s) for s in range(3)]
    test = [fake_capture("membrane", duration_s=1.0, seed=60, phase=0.2, sequence="test")]
    st = study_grid(caps, test=test, grids=("4x4", "5x5", "6x6"), model_type="mvlr")
    fits = [r["fit_mm mean"] for r in st.rows]
    assert [r["grid"] for r in st.rows] == ["4x4", "5x5", "6x6"]
    assert fits[0] > fits[1] > fits[2]  # nested polynomial spaces: more control points fit better
    assert all(r["surface_mm mean"] >= r["fit_mm mean"] * 0.5 for r in st.rows)
    write_study(st, tmp_path / "grid")
    assert (tmp_path / "grid" / "grid.png").is_file() and "6x6" in (tmp_path / "grid" / "study.md").read_text()


def test_study_transfer_finetuning_beats_zero_shot_and_scratch(tmp_path):
    # "reality" = the same robot seen through per-channel gain/offset-shifted sensors
    sim = _ds("joint", n=6, dur=3.0)
    real = _ds("joint", n=3, dur=3.0, gain=GAIN, offset=OFFSET)
    st = study_transfer(sim, real, fractions=(0.1, 1.0), model_type="fnn", strategies=("adapter",),
                        epochs=60, finetune_epochs=40, params=dict(lr=3e-3, batch_size=64, patience=15))
    methods = [(r["method"], r["fraction"]) for r in st.rows]
    assert methods == [("pretrained (no adaptation)", 0.0), ("from scratch", 0.1), ("fine-tuned (adapter)", 0.1),
                       ("from scratch", 1.0), ("fine-tuned (adapter)", 1.0)]
    g = {m: r["geodesic_deg mean"] for m, r in zip(methods, st.rows)}
    # the shift hurts; the adapter on all real data removes most of it
    assert g[("fine-tuned (adapter)", 1.0)] < 0.6 * g[("pretrained (no adaptation)", 0.0)]
    # with little real data, pre-training + adapter beats training from scratch
    assert g[("fine-tuned (adapter)", 0.1)] < 0.5 * g[("from scratch", 0.1)]
    assert st.rows[1]["n_real_frames"] < st.rows[3]["n_real_frames"]
    write_study(st, tmp_path / "transfer")
    assert (tmp_path / "transfer" / "transfer.png").is_file()


def test_study_transfer_refuses_sklearn_and_mismatch(joint_ds, membrane_ds):
    with pytest.raises(ConfigError):
        study_transfer(joint_ds, joint_ds, model_type="mvlr")
    with pytest.raises(LayoutMismatchError):
        study_transfer(joint_ds, membrane_ds)


def test_simulated_transfer_datasets_wiring(monkeypatch):
    import types

    import softsense.synth as synth
    from softsense.learn.studies import reality_gap, simulated_transfer_datasets

    calls = []

    def fake_sim(robot, *, duration_s, seed, episode=0, sequence="train", overrides=None, **kw):
        calls.append((seed, episode, sequence, overrides))
        shifted = overrides is not None
        cap = fake_capture(robot, duration_s=duration_s, seed=seed + episode + (7 if sequence == "test" else 0),
                           sequence=sequence, gain=GAIN if shifted else None, offset=OFFSET if shifted else None,
                           source=f"{robot}_{seed}_{sequence}{episode}.c3d")
        return types.SimpleNamespace(capture=cap)

    monkeypatch.setattr(synth, "simulate_episode", fake_sim)
    sim, real = simulated_transfer_datasets("joint", episodes=2, duration_s=0.5, seed=3)
    assert [c[3] is None for c in calls] == [True] * 3 + [False] * 3
    assert all(c[3] == reality_gap("joint") for c in calls[3:])
    assert {c[0] for c in calls[:3]} != {c[0] for c in calls[3:]}  # other seeds for "reality"
    for ds in (sim, real):
        assert ds.split_sizes()["test"] > 0 and ds.split_sizes()["train"] > 0
    # the shift is visible in the raw counts of the same motion
    assert not np.allclose(sim.arrays("test").x.mean(), real.arrays("test").x.mean(), rtol=1e-3)


def test_study_transfer_from_a_saved_pretrained_model_dir(tmp_path):
    """`study transfer --pretrained DIR`: a model directory (as `softsense train` writes it) stands
    in for the study's own pre-training and gives the same zero-shot row."""
    from softsense.learn.modeldir import load_model, save_model
    from softsense.learn.studies import TrainedModel

    sim = _ds("joint", n=3, dur=2.0)
    real = _ds("joint", n=2, dur=2.0, gain=GAIN, offset=OFFSET)
    pre = fit_on_dataset(sim, "fnn", epochs=3, seed=0)
    save_model(pre.estimator, tmp_path / "m", info=pre.info, onnx=None)
    est = load_model(tmp_path / "m")
    kw = dict(fractions=(1.0,), model_type="fnn", strategies=("heads",), epochs=3, finetune_epochs=2)
    a = study_transfer(sim, real, pretrained=pre, **kw)
    b = study_transfer(sim, real, pretrained=TrainedModel(est, dict(est.model_info_)), **kw)
    assert a.rows[0]["method"] == b.rows[0]["method"] == "pretrained (no adaptation)"
    assert abs(a.rows[0]["geodesic_deg mean"] - b.rows[0]["geodesic_deg mean"]) < 1e-6
