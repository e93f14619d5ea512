"""Domain randomisation: draws stay in their ranges, are seeded per episode, are recorded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softsense.errors import ConfigError
from softsense.robots import load_robot
from softsense.synth.randomize import (ParamRange, Randomization, episode_config, load_randomization,
                                       randomization_seed)


@pytest.fixture(scope="module")
def joint():
    return load_robot("joint")


@pytest.fixture(scope="module")
def ranges(joint):
    return load_randomization(joint)


def _get(tree, key):
    for p in key.split("."):
        tree = tree[p]
    return tree


def test_every_draw_stays_in_range_and_is_recorded(joint, ranges):
    nominal = joint.config
    for e in range(6):
        tree, drawn = ranges.overrides(nominal, ranges.draw_quantiles(3, e))
        assert set(drawn) == {r.key for r in ranges.ranges}
        for r in ranges.ranges:
            d = drawn[r.key]["drawn"]
            assert r.low - 1e-12 <= d <= r.high + 1e-12, r.key
            new, old = _get(tree, r.key), _get(nominal, r.key)
            if isinstance(old, dict):  # {nominal, range}: moved together, range still holds it
                lo, hi = new["range"]
                assert lo <= new["nominal"] <= hi
                if r.mode == "scale":
                    assert math.isclose(new["nominal"], old["nominal"] * d, rel_tol=1e-12)
                    assert math.isclose(hi - lo, (old["range"][1] - old["range"][0]) * d, rel_tol=1e-9)
                else:
                    assert math.isclose(new["nominal"], d) and math.isclose(hi - lo, old["range"][1] - old["range"][0])
            elif isinstance(old, list):
                np.testing.assert_allclose(new, np.asarray(old) * d)
            elif r.mode == "scale":
                assert math.isclose(new, old * d, rel_tol=1e-12)
            else:
                assert new == d


def test_seeded_per_episode_independent_of_order(ranges):
    a = [ranges.draw_quantiles(5, e).tolist() for e in range(4)]
    b = [ranges.draw_quantiles(5, e).tolist() for e in reversed(range(4))][::-1]
    assert a == b
    assert a[0] != a[1]
    assert ranges.draw_quantiles(5, 0, "test").tolist() != a[0]
    # another stream than the episode's own actuation/noise seed
    from softsense.synth.episode import episode_seed

    assert randomization_seed(5, 0).generate_state(2).tolist() != episode_seed(5, 0, "train").generate_state(2).tolist()


def test_episode_config_is_a_valid_build_with_a_record(joint, ranges):
    cfg, rec = episode_config(joint.config, ranges, 1, 2)
    from softsense.robots import robot_from_config

    built = robot_from_config(cfg)
    key = "robot.mechanics.cable_length_mm"
    assert built.mechanics.cable_length == pytest.approx(rec["drawn"][key]["value"] * 1e-3)
    assert rec["seed"] == 1 and rec["episode"] == 2 and rec["source"].endswith("joint.toml")
    assert [r["key"] for r in rec["ranges"]] == [r.key for r in ranges.ranges]
    assert cfg["episode"]["sensor_build_seed"] == rec["drawn"]["episode.sensor_build_seed"]["value"]


def test_widening_keeps_the_centre():
    r = ParamRange("a", "scale", 0.5, 2.0)
    w = r.widened(2.0)
    assert math.isclose(w.low * w.high, 1.0) and math.isclose(w.high, 4.0)
    a = ParamRange("b", "abs", 52.0, 58.0).widened(0.5)
    assert (a.low, a.high) == (53.5, 56.5)
    b = ParamRange("j", "abs", 0.2, 0.8, bounds=(0.0, 0.9)).widened(2.0)
    assert (b.low, b.high) == (0.0, 0.9)  # clipped to the physical limits
    s = ParamRange("seed", "abs", 0, 9, integer=True)
    assert s.widened(3.0) == s
    assert {s.value_at(u) for u in np.linspace(0, 1, 101)} == set(float(i) for i in range(10))
    with pytest.raises(ConfigError):
        Randomization((r,)).widened(0.0)


def test_bad_ranges_are_config_errors(tmp_path, joint):
    cases = {
        'x = 1': "non-empty",
        '[randomize]\n"robot.mechanics.no_such_key" = { low = 1.0, high = 2.0 }': "not in the robot config",
        '[randomize]\n"robot.mechanics.cable_length_mm" = { low = 3.0, high = 2.0 }': "low <= high",
        '[randomize]\n"robot.mechanics.cable_length_mm" = { scale = [0.0, 2.0] }': "scale",
        '[randomize]\n"robot.mechanics.cable_length_mm" = { lo = 1.0 }': "unknown fields",
        '[randomize]\n"robot.mechanics.cable_length_mm" = { low = 52.0, high = 58.0, bounds = [53.0, 60.0] }': "bounds",
        '[randomize]\n"robot.robot.kind" = { low = 1.0, high = 2.0 }': "not a number",
        '[randomize]\n"sensors.electronics.design_lux" = { low = 1.0, high = 2.0 }': "list",
        '[randomize]\n"robot.mechanics.laws.axial_stiffness_N_per_mm" = { low = -2.0, high = 1.0 }': "stiff",
    }
    for i, (text, msg) in enumerate(cases.items()):
        p = tmp_path / f"r{i}.toml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=msg):
            load_randomization(joint, p)


def test_simulate_randomize_records_draws_whatever_the_workers(tmp_path):
    import json

    from softsense.synth.commands import simulate_to_files

    kw = dict(duration=0.2, seed=4, episodes=2, overrides={"episode": {"optics": False}}, randomize="")
    simulate_to_files("joint", out=tmp_path / "a", workers=1, **kw)
    simulate_to_files("joint", out=tmp_path / "b", workers=2, **kw)
    drawn = []
    for d in ("a", "b"):
        side = sorted((tmp_path / d).glob("*.softsense.json"))
        assert len(side) == 2
        meta = [json.loads(p.read_text())["metadata"] for p in side]
        rec = [m["randomization"] for m in meta]
        assert [r["episode"] for r in rec] == [0, 1] and rec[0]["source"].endswith("joint.toml")
        # the recorded config is the drawn build
        for m, r in zip(meta, rec):
            cfg = m["provenance"]["config"]
            assert cfg["robot"]["mechanics"]["cable_length_mm"] == r["drawn"]["robot.mechanics.cable_length_mm"]["value"]
        drawn.append([r["drawn"] for r in rec])
        summary = json.loads(next((tmp_path / d).glob("simulate_*.json")).read_text())
        assert len(summary["randomization"]["ranges"]) == len(rec[0]["ranges"])
    assert drawn[0] == drawn[1]
    assert drawn[0][0] != drawn[0][1]


def test_follow_scales_a_key_by_the_drawn_factors(tmp_path):
    rb = load_robot("membrane")
    rnd = load_randomization(rb)
    assert rnd.follow and rnd.widened(2.0).follow == rnd.follow
    key, srcs = rnd.follow[0]
    q = np.random.default_rng(0).random(len(rnd.ranges))
    tree, drawn = rnd.overrides(rb.config, q)
    f = math.prod(drawn[k]["drawn"] for k in srcs)
    assert math.isclose(_get(tree, key), _get(rb.config, key) * f)
    assert drawn[key]["follows"] == list(srcs) and "follow" in rnd.record(drawn)
    base = (tmp_path / "r.toml")
    for bad in ('"robot.actuation.pressure_max_kPa" = ["robot.sheet.prestretch"]',  # not a scale range
                '"robot.actuation.pressure_max_kPa" = []',
                '"robot.material.c10_kPa" = ["robot.material.c10_kPa"]'):  # also drawn
        base.write_text('[randomize]\n"robot.material.c10_kPa" = { scale = [0.6, 1.6] }\n'
                        '"robot.sheet.prestretch" = { low = 1.0, high = 1.05 }\n[follow]\n' + bad + "\n")
        with pytest.raises(ConfigError):
            load_randomization(rb, base)
