"""build_dataset: targets, windows, drop accounting, splits by episode, layout checks."""

from __future__ import annotations

import numpy as np
import pytest

from softsense.capture.dataset import read_dataset, write_dataset
from softsense.errors import ConfigError, LayoutMismatchError
from softsense.learn.data import build_dataset, ldr_subsets, parse_grid, select_channels, thin_indices
from softsense.shape.bezier import bezier_evaluate
from softsense.shape.metrics import euler_zyx_to_matrix
from test_data_fakes import fake_capture, joint_params


def test_joint_targets_recover_known_transform():
    c = fake_capture("joint", duration_s=1.0, seed=1, noise=0.0)
    info, eps, rep = build_dataset([c], robot="joint", val_fraction=0.0, blocks=2)
    assert info.target_type == "rigid" and info.grid == (0, 0) and len(info.target_names) == 12
    y = np.concatenate([e.y for e in eps])
    t = np.concatenate([e.t for e in eps])
    p = joint_params(t)
    R = euler_zyx_to_matrix(p[:, :3])
    np.testing.assert_allclose(y[:, :9].reshape(-1, 3, 3), R, atol=1e-3)
    np.testing.assert_allclose(y[:, 9:], p[:, 3:], atol=5e-5)
    # markers are stored in the robot frame: bottom triangle centroid at the origin
    mk = np.concatenate([e.markers for e in eps])
    np.testing.assert_allclose(mk[:, :3].mean(axis=1), 0.0, atol=5e-5)


def test_windows_are_most_recent_samples():
    c = fake_capture("joint", duration_s=0.5, seed=2)
    info, eps, rep = build_dataset([c], robot="joint", window=10, val_fraction=0.0, blocks=2)
    s = c.sensors
    e = eps[0]
    # frame at time t: newest sample is k = t * 1000, window = samples k-9..k
    for i in (0, 5, len(e.t) - 1):
        k = int(round(e.t[i] * 1000))
        np.testing.assert_allclose(e.x[i], s.samples[k - 9:k + 1].astype(np.float32))
    # frame 0 (t = 0) has only one sample before it: dropped for want of a window
    assert rep.episodes[0].n_dropped_window == 1
    assert info.channels == tuple(f"LDR{i:02d}" for i in range(1, 13))


def test_membrane_targets_fit_markers():
    c = fake_capture("membrane", duration_s=0.5, seed=3)
    info, eps, rep = build_dataset([c], robot="membrane", grid="5x5", val_fraction=0.0, blocks=2)
    assert info.target_type == "bezier" and info.grid == (5, 5) and len(info.target_names) == 75
    assert info.uv.shape == (49, 2) and len(info.marker_names) == 49
    e = eps[0]
    surf = bezier_evaluate(e.y.reshape(-1, 5, 5, 3), info.uv)
    err = np.linalg.norm(surf - e.markers, axis=-1)
    assert np.nanmean(err) < 1e-3  # smooth bumps: a 5x5 patch fits to well under a mm
    assert np.all(np.isfinite(e.y))


def test_dropped_fit_frames_are_counted():
    # marker 0 missing in frames 10, 11, 12 -> a bottom marker of the joint -> no rigid fit
    c = fake_capture("joint", duration_s=1.0, seed=4, drop_frames=(10, 11, 12))
    info, eps, rep = build_dataset([c], robot="joint", val_fraction=0.0, blocks=2)
    assert sum(r.n_dropped_fit for r in rep.episodes) == 3
    assert sum(r.n_kept for r in rep.episodes) == 100 - 3 - 1  # 1 frame without window
    t = np.concatenate([e.t for e in eps])
    assert not np.any(np.isclose(t[:, None], [0.10, 0.11, 0.12]).any(axis=1))


def test_split_by_capture_and_test_sequence():
    caps = [fake_capture("joint", duration_s=0.3, seed=s, phase=s) for s in range(5)]
    test_md = fake_capture("joint", duration_s=0.3, seed=10, sequence="test")
    extra = fake_capture("joint", duration_s=0.3, seed=11)
    info, eps, rep = build_dataset(caps + [test_md], robot="joint", test=[extra], val_fraction=0.4, seed=3)
    by_src = {}
    for e in eps:
        by_src.setdefault(e.source, set()).add(e.split)
    assert all(len(v) == 1 for v in by_src.values())  # one split per capture
    splits = {src: next(iter(v)) for src, v in by_src.items()}
    assert splits[test_md.source] == "test" and splits[extra.source] == "test"
    assert sorted(splits[c.source] for c in caps) == ["train", "train", "train", "val", "val"]
    # the shuffle is seeded: same seed, same split; some other seed differs
    again = build_dataset(caps + [test_md], robot="joint", test=[extra], val_fraction=0.4, seed=3)[1]
    assert [e.split for e in again] == [e.split for e in eps]
    others = {tuple(e.split for e in build_dataset(caps, robot="joint", val_fraction=0.4, seed=s)[1])
              for s in range(6)}
    assert len(others) > 1


def test_single_capture_split_into_blocks_without_shared_samples():
    c = fake_capture("joint", duration_s=2.0, seed=5)
    info, eps, rep = build_dataset([c], robot="joint", val_fraction=0.2, blocks=10, seed=0)
    assert len(eps) == 10
    assert sum(e.split == "val" for e in eps) == 2
    assert any("contiguous time blocks" in n for n in rep.notes)
    # sensor samples used by train and val frames are disjoint
    used = {"train": set(), "val": set()}
    for e in eps:
        for tt in e.t:
            k = int(round(tt * 1000))
            used[e.split].update(range(k - 9, k + 1))
    assert not (used["train"] & used["val"])
    # 9 later blocks each drop their first frame (its window reaches into the previous block)
    assert sum(r.n_dropped_boundary for r in rep.episodes) == 9


def test_channel_mismatch_is_refused():
    a = fake_capture("joint", duration_s=0.2, seed=1)
    b = fake_capture("joint", duration_s=0.2, seed=2, channels=tuple(f"LDR{i:02d}" for i in range(12, 0, -1)))
    with pytest.raises(LayoutMismatchError, match="channels"):
        build_dataset([a, b], robot="joint")


def test_robot_mismatch_is_refused():
    a = fake_capture("membrane", duration_s=0.2, seed=1)
    with pytest.raises(LayoutMismatchError):
        build_dataset([a], robot="joint")


def test_roundtrip_through_hdf5(tmp_path):
    caps = [fake_capture("membrane", duration_s=0.3, seed=s, phase=s) for s in range(3)]
    info, eps, rep = build_dataset(caps, robot="membrane", grid=(4, 4), seed=1)
    p = write_dataset(tmp_path / "d.h5", info, eps)
    ds = read_dataset(p)
    assert ds.info.grid == (4, 4) and len(ds.episodes) == 3
    assert ds.info.provenance["config"]["seed"] == 1
    a = ds.arrays("train")
    assert a.x.shape[1:] == (10, 12) and a.y.shape[1] == 48


def test_ldr_subsets_and_select():
    m = ldr_subsets("membrane")
    assert m["1 LDR/module"] == ("LDR01", "LDR04", "LDR07", "LDR10")
    assert m["2 LDRs/module"] == ("LDR01", "LDR02", "LDR04", "LDR05", "LDR07", "LDR08", "LDR10", "LDR11")
    assert len(m["3 LDRs/module"]) == 12
    j = ldr_subsets("joint")
    assert j["1 LDR in 1 bellows"] == ("LDR01",) and j["4 LDRs in 1 bellows"] == ("LDR01", "LDR02", "LDR03", "LDR04")
    x = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    sel = select_channels(x, ("a", "b", "c", "d"), ("d", "b"))
    np.testing.assert_array_equal(sel, x[..., [3, 1]])
    with pytest.raises(LayoutMismatchError):
        select_channels(x, ("a", "b", "c", "d"), ("e",))


def test_parse_grid_and_thin():
    assert parse_grid("6x6") == (6, 6) and parse_grid([4, 5]) == (4, 5)
    with pytest.raises(ConfigError):
        parse_grid("five")
    assert thin_indices(10, None).tolist() == list(range(10))
    idx = thin_indices(100, 10)
    assert len(idx) == 10 and idx[0] == 0 and idx[-1] == 99
