"""The command-line pre-training on randomised builds is rest-calibrated as the sim-to-real study
is (issue #12): ``simulate --randomize`` records each episode's rest levels and the nominal
build's, ``dataset`` maps every episode's counts onto the nominal rest level (a per-channel
offset in u = ln(N / c - 1)), ``train`` records the reference in model.json, and
``calibrate-input --rest`` maps a real build onto that same reference.

One module fixture runs the commands on tiny sizes (2 train episodes + 1 test episode of 1 s
of the joint): it is also the end-to-end smoke test."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softsense import cli
from softsense.capture.io import read_capture
from softsense.capture.sensorlog import SensorLogWriter
from softsense.errors import ConfigError
from softsense.learn.data import build_dataset, episode_rest_calibration
from softsense.modelfile.calibration import counts_to_u
from softsense.robots import load_robot
from softsense.synth.randomize import episode_config, load_randomization
from softsense.synth.rest import NOMINAL_REST_SEED, episode_rest_seed, rest_levels_of, rest_recording

N = 1024.0


def _run(*argv: str) -> None:
    assert cli.main([str(a) for a in argv]) == 0


def _write_log(path: Path, channels, samples: np.ndarray) -> Path:
    with SensorLogWriter(path, tuple(channels), rate=1000.0) as w:
        for i, v in enumerate(samples):
            w.append(1.0 + i * 1e-3, i * 1000, i, v)
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("randcal")
    _run("simulate", "joint", "--duration", 1, "--episodes", 2, "--seed", 3, "--randomize", "--out", root / "sim")
    _run("simulate", "joint", "--duration", 1, "--episodes", 1, "--seed", 4, "--randomize", "--sequence", "test",
         "--out", root / "simt")
    caps = sorted((root / "sim").glob("*.csv")) + sorted((root / "simt").glob("*.csv"))
    _run("dataset", *caps, "--robot", "joint", "--val-fraction", 0.5, "--out", root / "sim.h5")
    _run("train", root / "sim.h5", "--model", "mvlr", "--out", root / "model", "--no-progress")
    return {"root": root, "caps": caps, "robot": load_robot("joint")}


def test_sidecar_records_rest_levels_equal_to_a_direct_simulation(run):
    rb = run["robot"]
    base = dict(rb.config)
    rnd = load_randomization(rb)
    nominal = rest_levels_of(base, seed=NOMINAL_REST_SEED)
    from softsense.learn.studies import simulated_rest_counts

    for path in run["caps"]:
        md = json.loads(Path(str(path) + ".softsense.json").read_text())["metadata"]
        rec = md["rest_levels"]
        assert rec["channels"] == list(rb.channels)
        cfg, _ = episode_config(base, rnd, md["seed"], md["episode"], md["sequence"])
        seed = episode_rest_seed(md["seed"], md["episode"], md["sequence"])
        assert rec["seed"] == seed and rec["duration_s"] == 3.0 and rec["nominal_seed"] == NOMINAL_REST_SEED
        direct = rest_levels_of(cfg, duration_s=rec["duration_s"], seed=seed)
        np.testing.assert_array_equal(rec["episode"], direct)
        np.testing.assert_array_equal(rec["nominal"], nominal)
        # the same recording the study simulates (softsense.learn.studies.simulated_rest_counts)
        np.testing.assert_array_equal(direct, np.median(simulated_rest_counts(cfg, duration_s=3.0, seed=seed), 0))
        # a drawn build rests elsewhere than the nominal one (the randomisation reaches the sensors)
        assert np.max(np.abs(direct - nominal)) > 5.0
    # train and test runs of different seeds share the one nominal reference
    recs = [json.loads(Path(str(p) + ".softsense.json").read_text())["metadata"]["rest_levels"]["nominal"]
            for p in run["caps"]]
    assert all(r == recs[0] for r in recs)


def test_dataset_calibration_is_the_closed_form_log_r_offset(run):
    caps = [read_capture(p) for p in run["caps"]]
    cal_info, cal_eps, rep = build_dataset(caps, robot="joint", val_fraction=0.5)
    raw_info, raw_eps, _ = build_dataset(caps, robot="joint", val_fraction=0.5, rest_calibrate=False)
    rec = cal_info.provenance["rest_calibration"]
    assert "rest_calibration" not in raw_info.provenance
    assert any("rest-calibrated" in n for n in rep.notes)
    ch = tuple(cal_info.channels)
    assert rec["channels"] == list(ch)
    nominal = np.asarray(caps[0].metadata["rest_levels"]["nominal"])
    np.testing.assert_array_equal(rec["reference_rest_levels"], nominal)
    for c, ec, er, erec in zip(caps, cal_eps, raw_eps, rec["episodes"]):
        lv = np.asarray(c.metadata["rest_levels"]["episode"])
        off = counts_to_u(nominal) - counts_to_u(lv)  # closed form: u_cal = u + u(nominal) - u(episode rest)
        np.testing.assert_allclose(erec["offset"], off, atol=1e-6)
        assert erec["uncalibrated"] == []
        x, xr = ec.x.astype(np.float64), er.x.astype(np.float64)
        inside = (xr > 1) & (xr < N - 1)
        d = counts_to_u(x) - counts_to_u(xr)
        np.testing.assert_allclose(d[inside], np.broadcast_to(off, d.shape)[inside], atol=2e-4)
        np.testing.assert_array_equal(ec.y, er.y)
        # the episode's own rest recording lands on the nominal rest levels
        rl = c.metadata["rest_levels"]
        cfg, _ = episode_config(dict(run["robot"].config), load_randomization(run["robot"]), c.metadata["seed"],
                                c.metadata["episode"], c.metadata["sequence"])
        rest = rest_recording(cfg, duration_s=rl["duration_s"], seed=rl["seed"])
        cal, _ = episode_rest_calibration(rl, nominal, ch)
        np.testing.assert_allclose(np.median(cal.transform(rest), 0), nominal, atol=0.05)
        assert np.max(np.abs(np.median(rest, 0) - nominal)) > 5.0


def test_dataset_modes_and_refusals(run):
    caps = [read_capture(p) for p in run["caps"]]
    bare = caps[0].with_metadata(rest_levels=None)  # as a capture without the record
    with pytest.raises(ConfigError, match="records no rest levels"):
        build_dataset([bare, *caps[1:]], robot="joint")
    with pytest.raises(ConfigError, match="records no rest levels"):
        build_dataset([bare], robot="joint", rest_calibrate=True)
    info, _, _ = build_dataset([bare], robot="joint")  # no capture records them: raw counts, as before
    assert "rest_calibration" not in info.provenance and info.provenance["config"]["rest_calibrate"] is False
    info, _, _ = build_dataset([bare, *caps[1:]], robot="joint", rest_calibrate=False)
    assert "rest_calibration" not in info.provenance
    other = dict(caps[1].metadata["rest_levels"])
    other["nominal"] = [v + 3.0 for v in other["nominal"]]
    with pytest.raises(ConfigError, match="different nominal builds"):
        build_dataset([caps[0], caps[1].with_metadata(rest_levels=other)], robot="joint")
    broken = dict(other, episode=other["episode"][:-1])
    with pytest.raises(ConfigError, match="rest_levels.episode"):
        build_dataset([caps[0].with_metadata(rest_levels=broken)], robot="joint")


def test_train_records_the_reference_in_model_json(run):
    from softsense.capture.dataset import read_dataset

    ds = read_dataset(run["root"] / "sim.h5")
    ref = ds.info.provenance["rest_calibration"]["reference_rest_levels"]
    minfo = json.loads((run["root"] / "model" / "model.json").read_text())
    rec = minfo["training"]["rest_calibration"]
    assert rec["inputs"] == "rest-calibrated counts" and rec["channels"] == minfo["channels"]
    assert rec["reference_rest_levels"] == ref
    # a channel subset keeps each channel's own reference, in the model's order
    out = run["root"] / "model_sub"
    _run("train", run["root"] / "sim.h5", "--model", "mvlr", "--channels", "LDR05,LDR02", "--out", out,
         "--no-progress")
    sub = json.loads((out / "model.json").read_text())["training"]["rest_calibration"]
    ch = list(ds.info.channels)
    assert sub["channels"] == ["LDR05", "LDR02"]
    assert sub["reference_rest_levels"] == [ref[ch.index("LDR05")], ref[ch.index("LDR02")]]


def test_calibrate_input_maps_a_real_build_onto_the_recorded_reference(run):
    root, rb = run["root"], run["robot"]
    minfo = json.loads((root / "model" / "model.json").read_text())
    ref = np.asarray(minfo["training"]["rest_calibration"]["reference_rest_levels"])
    ch = minfo["channels"]
    # a "real" build: another draw of the ranges, its rest recorded for 3 s
    cfg, _ = episode_config(dict(rb.config), load_randomization(rb), 99, 0, "train")
    rest = rest_recording(cfg, duration_s=3.0, seed=123)
    log = _write_log(root / "real_rest.log", ch, rest)
    _run("calibrate-input", root / "model", "--rest", log, "--out", root / "model_cal")
    cal_info = json.loads((root / "model_cal" / "model.json").read_text())
    cal = cal_info["input_calibration"]
    assert cal_info["training"]["rest_calibration"] == minfo["training"]["rest_calibration"]  # kept
    assert "training reference" in cal["source"]["reference"]
    np.testing.assert_allclose(cal["offset"], counts_to_u(ref) - counts_to_u(np.median(rest, 0)), atol=1e-9)
    assert cal["source"]["rest_levels_reference"] == ref.round(3).tolist()
    # the recorded reference is used, not a re-simulation: a model recording other levels gets them
    mj = root / "model" / "model.json"
    moved = json.loads(mj.read_text())
    moved["training"]["rest_calibration"]["reference_rest_levels"] = (ref + 10.0).tolist()
    alt = root / "model_alt"
    import shutil

    shutil.copytree(root / "model", alt)
    (alt / "model.json").write_text(json.dumps(moved))
    _run("calibrate-input", alt, "--rest", log, "--out", root / "model_alt_cal")
    cal2 = json.loads((root / "model_alt_cal" / "model.json").read_text())["input_calibration"]
    np.testing.assert_allclose(cal2["offset"], counts_to_u(ref + 10.0) - counts_to_u(np.median(rest, 0)), atol=1e-9)
    # --robot asks for the simulated nominal rest instead (noise-free steady level)
    from softsense.learn.calibrate_commands import reference_rest

    _run("calibrate-input", root / "model", "--rest", log, "--robot", "joint", "--out", root / "model_sim_cal")
    cal3 = json.loads((root / "model_sim_cal" / "model.json").read_text())["input_calibration"]
    np.testing.assert_allclose(cal3["offset"], counts_to_u(reference_rest(rb)) - counts_to_u(np.median(rest, 0)),
                               atol=1e-9)


def test_resumed_run_keeps_episodes_only_with_their_rest_levels(run, tmp_path):
    import shutil

    from softsense.synth.commands import simulate_to_files

    out = tmp_path / "sim"
    shutil.copytree(run["root"] / "sim", out)
    recs = simulate_to_files("joint", duration=1.0, seed=3, out=out, episodes=2, randomize="")
    assert [r.get("skipped") for r in recs] == [True, True]
    # an episode written before the record existed is simulated again (and then records it)
    side = Path(str(recs[0]["path"]) + ".softsense.json")
    obj = json.loads(side.read_text())
    before = obj["metadata"].pop("rest_levels")
    side.write_text(json.dumps(obj))
    recs = simulate_to_files("joint", duration=1.0, seed=3, out=out, episodes=2, randomize="")
    assert [bool(r.get("skipped")) for r in recs] == [False, True]
    assert json.loads(side.read_text())["metadata"]["rest_levels"] == before


def test_evaluate_refuses_to_calibrate_twice(run, capsys):
    """A calibrate-input model on a rest-calibrated dataset would calibrate the counts twice:
    one line, exit 2; on the raw dataset of the same captures it evaluates."""
    root, rb = run["root"], run["robot"]
    minfo = json.loads((root / "model" / "model.json").read_text())
    cfg, _ = episode_config(dict(rb.config), load_randomization(rb), 98, 0, "train")
    log = _write_log(root / "real_rest2.log", minfo["channels"], rest_recording(cfg, duration_s=3.0, seed=5))
    _run("calibrate-input", root / "model", "--rest", log, "--out", root / "model_cal2")
    capsys.readouterr()
    assert cli.main(["evaluate", str(root / "model_cal2"), str(root / "sim.h5")]) == 2
    err = capsys.readouterr().err
    assert "calibrated twice" in err and len(err.strip().splitlines()) == 1
    _run("dataset", *run["caps"], "--robot", "joint", "--val-fraction", 0.5, "--rest-calibrate", "off",
         "--out", root / "sim_raw.h5")
    assert cli.main(["evaluate", str(root / "model_cal2"), str(root / "sim_raw.h5")]) == 0
