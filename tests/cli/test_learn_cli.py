"""The learning commands end to end through softsense.cli.main (registry entries patched in)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from softsense import cli
from softsense.capture.io import write_capture

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "learn"))
from test_data_fakes import fake_capture  # noqa: E402

torch.set_num_threads(1)

ENTRIES = {name: (f"softsense.learn.commands:{name}", name) for name in
           ("dataset", "train", "evaluate", "report", "study", "finetune")}


@pytest.fixture(autouse=True)
def registry(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", {**cli.COMMANDS, **ENTRIES})


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("caps")
    out = {"train": [], "test": []}
    for s in range(3):
        p = d / f"joint_{s}.c3d"
        write_capture(fake_capture("joint", duration_s=1.5, seed=s, phase=0.6 * s), p)
        out["train"].append(str(p))
    p = d / "joint_test.c3d"
    write_capture(fake_capture("joint", duration_s=1.5, seed=40, phase=0.3, sequence="test"), p)
    out["test"].append(str(p))
    p = d / "joint_swapped.c3d"
    write_capture(fake_capture("joint", duration_s=1.0, seed=41,
                               channels=tuple(f"LDR{i:02d}" for i in range(12, 0, -1))), p)
    out["swapped"] = str(p)
    return out


def test_dataset_train_evaluate_report(files, tmp_path, capsys):
    data = tmp_path / "d.h5"
    assert cli.main(["dataset", *files["train"], *files["test"], "--robot", "joint", "--out", str(data),
                     "--val-fraction", "0.34"]) == 0
    out = capsys.readouterr().out
    assert "frames per split" in out and data.is_file()
    model = tmp_path / "m"
    assert cli.main(["train", str(data), "--model", "mvlr", "--out", str(model), "--no-progress"]) == 0
    mj = json.loads((model / "model.json").read_text())
    assert mj["model_type"] == "mvlr" and "test" in mj["metrics"]
    capsys.readouterr()
    res = tmp_path / "r.json"
    assert cli.main(["evaluate", str(model), str(data), "--json", "--out", str(res)]) == 0
    summ = json.loads(capsys.readouterr().out)
    assert summ["split"] == "test" and summ["summary"]["translation_mm"]["mean"] > 0
    assert mj["metrics"]["test"]["translation_mm"]["mean"] == pytest.approx(summ["summary"]["translation_mm"]["mean"])
    rep = tmp_path / "rep"
    assert cli.main(["report", str(res), "--out", str(rep)]) == 0
    assert (rep / "report.md").is_file() and (rep / "comparison.png").is_file()
    # a dataset whose channels are in another order is refused, nothing written
    swapped = tmp_path / "s.h5"
    assert cli.main(["dataset", files["swapped"], "--robot", "joint", "--val-fraction", "0",
                     "--out", str(swapped)]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", str(model), str(swapped), "--split", "train", "--out", str(tmp_path / "x.json")]) == 2
    assert "channels" in capsys.readouterr().err and not (tmp_path / "x.json").exists()


def test_finetune_and_mismatch(files, tmp_path, capsys):
    data = tmp_path / "d.h5"
    assert cli.main(["dataset", *files["train"], "--test", *files["test"], "--robot", "joint",
                     "--out", str(data)]) == 0
    model = tmp_path / "fnn"
    assert cli.main(["train", str(data), "--model", "fnn", "--epochs", "3", "--out", str(model),
                     "--no-progress", "--threads", "1"]) == 0
    assert not (tmp_path / "fnn.checkpoint").exists()
    # an interrupted run's checkpoint is never deleted silently: refused unless --resume / --restart
    ck = tmp_path / "fnn2.checkpoint"
    ck.mkdir()
    (ck / "state.pt").write_bytes(b"52 epochs of work")
    args = ["train", str(data), "--model", "fnn", "--epochs", "2", "--out", str(tmp_path / "fnn2"), "--no-progress",
            "--threads", "1"]
    assert cli.main(args) == 2
    assert "--resume" in capsys.readouterr().err and (ck / "state.pt").exists() and not (tmp_path / "fnn2").exists()
    assert cli.main(args + ["--restart"]) == 0 and not ck.exists() and (tmp_path / "fnn2" / "model.json").exists()
    ft = tmp_path / "ft"
    assert cli.main(["finetune", str(model), *files["train"][:2], "--test", *files["test"], "--epochs", "2",
                     "--fraction", "0.5", "--out", str(ft), "--no-progress"]) == 0
    mj = json.loads((ft / "model.json").read_text())
    assert mj["training"]["finetune"]["strategy"] == "adapter"
    assert mj["channels"] == json.loads((model / "model.json").read_text())["channels"]
    assert "test_before_finetune" in mj["metrics"]
    # from a dataset built with the model's layout, heads only
    ft2 = tmp_path / "ft2"
    assert cli.main(["finetune", str(model), str(data), "--strategy", "heads", "--epochs", "2", "--min-steps", "0",
                     "--out", str(ft2), "--no-progress"]) == 0
    mj2 = json.loads((ft2 / "model.json").read_text())
    assert mj2["training"]["finetune"]["strategy"] == "heads"
    assert mj2["input_norm"] == json.loads((model / "model.json").read_text())["input_norm"]
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert cli.main(["finetune", str(model), files["swapped"], "--out", str(bad), "--no-progress"]) == 2
    assert "channels" in capsys.readouterr().err
    assert not bad.exists()
    # mvlr models cannot be fine-tuned: a clear error, exit 2
    lin = tmp_path / "lin"
    assert cli.main(["train", str(data), "--model", "mvlr", "--out", str(lin), "--no-progress"]) == 0
    assert cli.main(["finetune", str(lin), *files["train"][:1], "--out", str(tmp_path / "x")]) == 2


def test_dataset_refuses_mismatched_channels(files, tmp_path, capsys):
    out = tmp_path / "bad.h5"
    assert cli.main(["dataset", files["train"][0], files["swapped"], "--robot", "joint", "--out", str(out)]) == 2
    assert "LDR" in capsys.readouterr().err and not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_study_ldrs_cli(files, tmp_path, capsys):
    data = tmp_path / "d.h5"
    assert cli.main(["dataset", *files["train"], *files["test"], "--robot", "joint", "--out", str(data)]) == 0
    out = tmp_path / "ldrs"
    assert cli.main(["study", "ldrs", str(data), "--model", "mvlr", "--out", str(out)]) == 0
    d = json.loads((out / "study.json").read_text())
    assert [r["n_channels"] for r in d["rows"]] == [1, 4, 12]
    assert (out / "ldrs.png").is_file() and (out / "ldrs_hist.png").is_file()
    assert "ldrs_hist.png" in (out / "study.md").read_text()
    assert cli.main(["study", "transfer", "--out", str(tmp_path / "t")]) == 2


def test_strategy_choices_are_the_library_ones():
    from softsense.learn.commands import _STRATEGIES, _kv_params
    from softsense.learn.finetune import STRATEGIES

    assert _STRATEGIES == STRATEGIES
    assert _kv_params(["hidden=50", "lr=1e-3", "act=tanh"]) == {"hidden": 50, "lr": 1e-3, "act": "tanh"}
    assert _kv_params(None) is None


def test_study_transfer_flags_parse():
    """The issue's scenario flags reach the study's arguments; a bad KEY=VALUE is a ConfigError."""
    import argparse

    import pytest

    from softsense.errors import ConfigError
    from softsense.learn.commands import _kv_params, configure_study

    ap = argparse.ArgumentParser()
    configure_study(ap)
    a = ap.parse_args(["transfer", "--sim-data", "s.h5", "--real-data", "r.h5", "--fraction-mode", "sequential",
                       "--val-tail", "0.25", "--strategies", "l2sp", "warm", "--scratch-params", "hidden=50",
                       "--auto-min-block-s", "2", "--pretrained", "m", "--out", "o"])
    assert (a.fraction_mode, a.val_tail, a.strategies, a.scratch_params, a.auto_min_block_s, a.pretrained) == \
        ("sequential", 0.25, ["l2sp", "warm"], ["hidden=50"], 2.0, "m")
    with pytest.raises(SystemExit):
        ap.parse_args(["transfer", "--fraction-mode", "random", "--out", "o"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        _kv_params(["hidden"])
