"""HDF5 dataset: round trip, split concatenation, atomic write, rejection of foreign files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from softsense.capture.dataset import DatasetInfo, Episode, read_dataset, write_dataset
from softsense.errors import FormatError
from softsense.provenance import provenance


def _info(uv=True):
    return DatasetInfo(robot="membrane", target_type="bezier", grid=(5, 5), window=10, sensor_rate=1000.0,
                       marker_rate=100.0, channels=tuple(f"LDR{i:02d}" for i in range(1, 13)),
                       channel_units=("counts",) * 12, target_names=tuple(f"c{i}" for i in range(75)),
                       marker_names=("membrane:G11", "membrane:G12", "membrane:F1"),
                       uv=np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 1.0]]) if uv else None,
                       provenance=provenance(tool="test", config={"a": 1}, seed=7))


def _episode(name, split, n, seed):
    rng = np.random.default_rng(seed)
    mk = rng.normal(size=(n, 3, 3))
    mk[0, 1] = np.nan
    return Episode(name=name, split=split, x=rng.integers(0, 1024, (n, 10, 12)).astype(np.float32),
                   y=rng.normal(size=(n, 75)), t=np.arange(n) / 100.0, markers=mk, source=f"{name}.csv",
                   sequence="train" if split != "test" else "test", n_dropped=seed)


def test_round_trip_and_layout(tmp_path):
    eps = [_episode("ep_b", "train", 7, 1), _episode("ep_a", "val", 4, 2), _episode("ep_c", "train", 5, 3),
           _episode("ep_t", "test", 3, 4)]
    p = write_dataset(tmp_path / "d.h5", _info(), eps)
    with h5py.File(p) as f:
        assert f.attrs["format"] == "softsense-dataset" and f.attrs["format_version"] == 1
        assert f["episodes/ep_b/x"].dtype == np.float32 and f["episodes/ep_b/x"].compression == "gzip"
        assert f["episodes/ep_b"].attrs["n_frames"] == 7 and f["uv"].shape == (3, 2)
    ds = read_dataset(p)
    assert ds.info.grid == (5, 5) and ds.info.channels == _info().channels
    assert ds.info.provenance["seed"] == 7
    assert [e.name for e in ds.episodes] == ["ep_b", "ep_a", "ep_c", "ep_t"]  # written order kept
    for a, b in zip(eps, ds.episodes):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.markers, b.markers)  # NaN positions equal too
        assert (a.split, a.source, a.sequence, a.n_dropped) == (b.split, b.source, b.sequence, b.n_dropped)
    tr = ds.arrays("train")
    assert tr.x.shape == (12, 10, 12) and tr.y.shape == (12, 75) and tr.markers.shape == (12, 3, 3)
    np.testing.assert_array_equal(tr.episode, [0] * 7 + [2] * 5)
    np.testing.assert_array_equal(tr.x[7:], eps[2].x)
    assert ds.arrays("val").x.shape[0] == 4 and ds.arrays("test").t.shape == (3,)
    assert ds.split_sizes() == {"train": 12, "val": 4, "test": 3}


def test_rigid_without_uv_and_empty_split(tmp_path):
    info = _info(uv=False)._replace(target_type="rigid", grid=(0, 0), target_names=tuple(f"y{i}" for i in range(12)))
    ep = _episode("e", "train", 3, 0)
    ep = ep._replace(y=np.zeros((3, 12)))
    ds = read_dataset(write_dataset(tmp_path / "r.h5", info, [ep]))
    assert ds.info.uv is None and ds.info.grid == (0, 0)
    assert ds.arrays("val").x.shape == (0, 10, 12)


def test_interrupted_write_leaves_no_file(tmp_path):
    def episodes():
        yield _episode("one", "train", 5, 1)
        raise RuntimeError("simulated crash mid-write")

    target = tmp_path / "d.h5"
    with pytest.raises(RuntimeError):
        write_dataset(target, _info(), episodes())
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no temp file left behind either


def test_interrupted_overwrite_keeps_old_file(tmp_path):
    target = write_dataset(tmp_path / "d.h5", _info(), [_episode("old", "train", 2, 1)])
    bad = _episode("bad", "train", 3, 2)._replace(y=np.zeros((3, 4)))  # wrong D
    with pytest.raises(ValueError):
        write_dataset(target, _info(), [_episode("new", "train", 2, 1), bad])
    assert [e.name for e in read_dataset(target).episodes] == ["old"]


def test_not_a_dataset(tmp_path):
    p = tmp_path / "x.h5"
    p.write_text("hello")
    with pytest.raises(FormatError):
        read_dataset(p)
    with h5py.File(tmp_path / "y.h5", "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(FormatError, match="not a softsense dataset"):
        read_dataset(tmp_path / "y.h5")
