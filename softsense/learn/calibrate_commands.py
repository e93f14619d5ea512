"""``softsense calibrate-input`` and ``softsense calibration-sequence``: input calibration of a
new robot build, written into a model directory (``input_calibration``, see
:mod:`softsense.modelfile.calibration` and :mod:`softsense.learn.calibration`).

Rest calibration (no Vicon): a rest recording of the real robot (``softsense live --record``
or any capture the capture reader reads: sensor log, Nexus CSV, C3D; ~3 s at zero pressure,
no payload, robot untouched) gives per channel the offset in ``u = ln(N / c - 1)`` that maps the
real rest level onto the simulated one::

    softsense calibrate-input MODEL_DIR --rest rest.log --out MODEL_CAL

Guided calibration: ``calibration-sequence`` writes a CSV of pressure steps (each chamber alone
to 25/50/75/100 % of its working pressure, pairs of chambers at 50 %, rest between) that the
user plays on the pump/valves while recording the sensors (the sensor runtime has no actuation
output); ``calibrate-input --guided REC --sequence SEQ.csv`` fits gain and offset in ``u`` per
channel (:meth:`~softsense.learn.calibration.LogRCalibration.fit_guided`) between the recording
and the same steps simulated on the model's robot (static equilibria, noise-free)::

    softsense calibration-sequence MODEL_DIR --out seq.csv
    softsense calibrate-input MODEL_DIR --guided poses.log --sequence seq.csv --out MODEL_CAL

The rest reference of a model trained on rest-calibrated inputs (``softsense dataset`` of
``simulate --randomize`` captures: model.json ``training.rest_calibration``) is the one its
training inputs were mapped onto, ``reference_rest_levels``: ``--rest`` uses exactly those
levels, so the real build lands where every pre-training build did. Otherwise (a model trained
on raw counts, or one written before the record existed) the simulated reference is the
*nominal* build of the model's robot (``model.json`` ``robot``, or ``--robot``, with
``--set``/``--config`` overrides), simulated on the fly (noise-free steady rest). Giving
``--robot``, ``--set`` or ``--config`` asks for that simulated reference even when the model
records one (with a warning). ``--reference FILE`` gives a recorded reference instead (a
simulated rest recording for ``--rest``; a recording of the sequence on the reference build for
``--guided``).

Checks before any output (each one line, exit 2, no output directory): the recording's sensor
channels are the model's (same names); a rest recording is at rest: chamber pressures below
:data:`REST_MAX_PRESSURE_PA` where the file has pressure channels, no payload where it has a
payload channel, and no channel's 0.1 s block medians spreading over more than
:data:`REST_MAX_MOTION_COUNTS`; at least :data:`REST_MIN_S` of samples. A channel saturated at
rest (median within :data:`SATURATION_MARGIN_COUNTS` of 0 or full scale) carries no calibration
information: it is left uncalibrated (gain 1, offset 0), listed in the record's
``uncalibrated`` and warned about; the other channels are calibrated.
"""

from __future__ import annotations

import argparse
import csv
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softsense._io import echo
from softsense.errors import ConfigError, FormatError, LayoutMismatchError

__all__ = [
    "REST_MAX_PRESSURE_PA", "REST_MAX_MOTION_COUNTS", "REST_MIN_S", "SATURATION_MARGIN_COUNTS",
    "SEQUENCE_MAGIC", "GUIDED_GAIN_RANGE",
    "Recording", "read_recording", "check_rest", "saturated_channels", "guided_sequence", "write_sequence",
    "read_sequence", "reference_rest", "reference_guided", "recorded_rest_reference", "calibrate_model_dir",
    "configure_calibrate_input", "run_calibrate_input", "configure_calibration_sequence",
    "run_calibration_sequence",
]

log = logging.getLogger(__name__)

#: a rest recording's chamber pressures must stay below this (Pa; 1 kPa: 3 % of the joint's
#: 30 kPa working range, above a gauge sensor's zero error, e.g. +-0.25 % FS of a 100 kPa sensor)
REST_MAX_PRESSURE_PA = 1000.0
#: largest spread of a channel's 0.1 s block medians at rest (counts). At rest the block medians
#: scatter by ~0.2 LSB (ADC noise <= 1.75 LSB rms, the top of the randomised range, over 100
#: samples); 6 counts is ~30 times that, and smaller than the change a few kPa in one chamber
#: makes on the joint's channels (tens of counts: ``tests/learn/test_calibrate_input.py``)
REST_MAX_MOTION_COUNTS = 6.0
#: shortest rest recording accepted (s; 3 s recommended)
REST_MIN_S = 1.0
#: a rest median within this many counts of 0 or full scale is saturated
SATURATION_MARGIN_COUNTS = 2.0
#: guided fit: a per-channel gain in u outside this range means the recording does not follow
#: the sequence (the LDR exponent gamma varies 0.5-0.8 across the GL55xx series: gains 0.6-1.6)
GUIDED_GAIN_RANGE = (0.25, 4.0)
SEQUENCE_MAGIC = "# softsense-calibration-sequence 1"
_SEQ_LEVELS = (0.25, 0.5, 0.75, 1.0)


# ----------------------------------------------------------------------------- recordings


class Recording:
    """The sensor channels of a recording, in the model's channel order.

    counts : (T, C) float64 counts (rows with a missing sample dropped); rate : Hz;
    pressures : (T, P) float64 Pa or None (no pressure channels); payload : (T,) kg or None;
    path : the file
    """

    def __init__(self, path: Path, counts: np.ndarray, rate: float, pressures: np.ndarray | None,
                 payload: np.ndarray | None, pressure_names: tuple[str, ...] = ()):
        self.path, self.counts, self.rate = path, counts, rate
        self.pressures, self.payload, self.pressure_names = pressures, payload, pressure_names

    @property
    def duration_s(self) -> float:
        return self.counts.shape[0] / self.rate


def read_recording(path: str | Path, channels: Sequence[str]) -> Recording:
    """Read the model's ``channels`` from a capture file (sensor log, Nexus CSV, C3D) by name.

    The file's sensor channels (its ``counts`` channels of device ``softsense LDR``, or every
    ``counts`` channel when none is on that device) must be exactly ``channels`` (any order):
    :class:`LayoutMismatchError` otherwise. Pressure channels: device ``softsense Pressure`` or
    unit Pa / kPa; payload: the ``payload`` channel of device ``softsense Load``.
    """
    from softsense.capture.io import read_capture
    from softsense.capture.types import ACTUATION_DEVICE, LOAD_DEVICE, SENSOR_DEVICE

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"recording {path} does not exist")
    cap = read_capture(path)
    a = cap.analogs
    if a is None or not a.channels:
        raise FormatError(path, "has no analog channels", expected="the sensor channels " + ", ".join(channels))
    cnt = [i for i, u in enumerate(a.units) if str(u).lower() == "counts"]
    sens = [i for i in cnt if a.devices[i] == SENSOR_DEVICE] or cnt
    have = [a.channels[i] for i in sens]
    if sorted(have) != sorted(channels):
        from softsense.modelfile.format import _fmt_channels

        raise LayoutMismatchError(f"{path}: sensor channels {_fmt_channels(have) if have else '(none)'} differ from "
                                  f"the model's {_fmt_channels(channels)}")
    idx = [a.channels.index(c) for c in channels]
    x = np.asarray(a.samples[:, idx], np.float64)
    ok = np.isfinite(x).all(axis=1)
    pidx = [i for i, (d, u) in enumerate(zip(a.devices, a.units)) if d == ACTUATION_DEVICE or u in ("Pa", "kPa")]
    pres = None
    if pidx:
        scale = np.array([1e3 if a.units[i] == "kPa" else 1.0 for i in pidx])
        pres = np.asarray(a.samples[:, pidx], np.float64)[ok] * scale
    lidx = [i for i, (d, c) in enumerate(zip(a.devices, a.channels)) if d == LOAD_DEVICE and c == "payload"]
    payload = np.asarray(a.samples[:, lidx[0]], np.float64)[ok] if lidx else None
    return Recording(path, x[ok], float(a.rate), pres, payload, tuple(a.channels[i] for i in pidx))


def saturated_channels(levels: np.ndarray, channels: Sequence[str], full_scale: float) -> list[str]:
    """Names of channels whose level (C,) counts lies within SATURATION_MARGIN_COUNTS of 0 or of
    the full scale (an ADC at its rail: no calibration information)."""
    lv = np.asarray(levels, np.float64)
    bad = (lv <= SATURATION_MARGIN_COUNTS) | (lv >= full_scale - 1.0 - SATURATION_MARGIN_COUNTS)
    return [c for c, b in zip(channels, bad) if b]


def check_rest(rec: Recording, channels: Sequence[str], full_scale: float, what: str = "rest recording") -> None:
    """Refuse (:class:`FormatError` naming the file) a recording that is not of the robot at
    rest: too short, pressurised, loaded, or a (non-saturated) channel moving."""
    n = rec.counts.shape[0]
    if n == 0 or rec.duration_s < REST_MIN_S:
        raise FormatError(rec.path, f"{rec.duration_s:.2f} s of complete sensor samples",
                          expected=f"a {what} of at least {REST_MIN_S:g} s (3 s recommended)")
    if rec.pressures is not None and rec.pressures.size:
        p = np.percentile(np.abs(rec.pressures), 99, axis=0)
        j = int(np.argmax(p))
        if p[j] > REST_MAX_PRESSURE_PA:
            raise FormatError(rec.path, f"chamber pressure {rec.pressure_names[j]} reaches {p[j] / 1e3:.2f} kPa: "
                              f"not a {what}", expected=f"zero pressure (|p| < {REST_MAX_PRESSURE_PA / 1e3:g} kPa)")
    if rec.payload is not None and rec.payload.size and float(np.nanmax(np.abs(rec.payload))) > 1e-3:
        raise FormatError(rec.path, f"payload {float(np.nanmax(rec.payload)) * 1e3:.0f} g: not a {what}",
                          expected="no payload")
    med = np.median(rec.counts, axis=0)
    sat = set(saturated_channels(med, channels, full_scale))
    b = max(1, int(round(0.1 * rec.rate)))
    k = n // b
    if k >= 2:
        blocks = np.median(rec.counts[: k * b].reshape(k, b, -1), axis=1)
        spread = blocks.max(axis=0) - blocks.min(axis=0)
        for j, c in enumerate(channels):
            if c not in sat and spread[j] > REST_MAX_MOTION_COUNTS:
                raise FormatError(rec.path, f"channel {c} moves by {spread[j]:.0f} counts during the recording: "
                                  f"not a {what}", expected=f"the robot at rest (< {REST_MAX_MOTION_COUNTS:g} counts)")


# ----------------------------------------------------------------------------- sequences


def guided_sequence(n_chambers: int, pressure_max_pa: float, *, hold_s: float = 3.0, rest_s: float = 3.0,
                    levels: Sequence[float] = _SEQ_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """The guided calibration sequence: (S,) float64 step durations (s) and (S, n) float64
    chamber pressures (Pa). Rest; each chamber alone at ``levels`` x ``pressure_max_pa``, then
    rest; each pair of neighbouring chambers at 50 %, then rest."""
    if not (hold_s > 0 and rest_s > 0 and pressure_max_pa > 0):
        raise ConfigError("hold and rest times and the pressure must be positive")
    if any(not 0 < float(v) <= 1 for v in levels):
        raise ConfigError(f"levels must be fractions in (0, 1], got {list(levels)}")
    n = int(n_chambers)
    steps, durs = [np.zeros(n)], [rest_s]
    for c in range(n):
        for v in levels:
            p = np.zeros(n)
            p[c] = float(v) * pressure_max_pa
            steps.append(p)
            durs.append(hold_s)
        steps.append(np.zeros(n))
        durs.append(rest_s)
    if n >= 2:
        for c in range(n if n > 2 else 1):
            p = np.zeros(n)
            p[c] = p[(c + 1) % n] = 0.5 * pressure_max_pa
            steps.append(p)
            durs.append(hold_s)
            steps.append(np.zeros(n))
            durs.append(rest_s)
    return np.asarray(durs, np.float64), np.asarray(steps, np.float64)


def write_sequence(path: str | Path, durations: np.ndarray, pressures: np.ndarray, *, robot: str,
                   layout_id: str | None) -> Path:
    """Write a sequence CSV (kPa at the file boundary), atomically."""
    from softsense._io import atomic_open

    n = pressures.shape[1]
    start = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    with atomic_open(path, "w", newline="") as fh:
        fh.write(f"{SEQUENCE_MAGIC}\n")
        fh.write(f"# robot {robot}, layout {layout_id}, {n} chambers; hold each step for duration_s, "
                 f"total {float(durations.sum()):g} s; record the sensors throughout\n")
        w = csv.writer(fh)
        w.writerow(["step", "start_s", "duration_s", *(f"P{j + 1}_kPa" for j in range(n))])
        for i, (t, d, p) in enumerate(zip(start, durations, pressures)):
            w.writerow([i, f"{t:.10g}", f"{d:.10g}", *(f"{v / 1e3:.10g}" for v in p)])
    return Path(path)


def read_sequence(path: str | Path, n_chambers: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a sequence CSV -> (S,) durations s, (S, n) pressures Pa. FormatError with the line."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sequence file {path} does not exist")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read ({exc})") from None
    if not lines or lines[0].strip() != SEQUENCE_MAGIC:
        raise FormatError(path, "not a calibration sequence", line=1, expected=f"first line {SEQUENCE_MAGIC!r}")
    rows = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        raise FormatError(path, "no header line", expected="step,start_s,duration_s,P1_kPa,...")
    hline, header = rows[0]
    cols = [c.strip() for c in header.split(",")]
    pcols = cols[3:]
    if cols[:3] != ["step", "start_s", "duration_s"] or not pcols or \
            pcols != [f"P{j + 1}_kPa" for j in range(len(pcols))]:
        raise FormatError(path, f"header {header!r}", line=hline, expected="step,start_s,duration_s,P1_kPa,P2_kPa,...")
    if n_chambers is not None and len(pcols) != int(n_chambers):
        raise LayoutMismatchError(f"{path}: {len(pcols)} chamber pressures; the model's robot has {n_chambers} chambers")
    durs, pres = [], []
    for ln, text in rows[1:]:
        parts = [p.strip() for p in text.split(",")]
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            vals = []
        if len(vals) != len(cols) or not all(np.isfinite(vals)) or vals[2] <= 0:
            raise FormatError(path, f"bad row {text!r}", line=ln,
                              expected=f"{len(cols)} finite numbers, duration_s > 0")
        durs.append(vals[2])
        pres.append([v * 1e3 for v in vals[3:]])
    if not durs:
        raise FormatError(path, "no steps", expected="one row per step")
    return np.asarray(durs), np.asarray(pres)


# ----------------------------------------------------------------------------- references


def _robot(name: str, overrides: Any):
    from softsense.robots import load_robot

    return load_robot(name, overrides)


def _check_robot(rb: Any, minfo: Mapping[str, Any]) -> None:
    if tuple(rb.channels) != tuple(minfo["channels"]):
        raise LayoutMismatchError(f"the reference robot {rb.name!r} has channels {list(rb.channels)}; the model "
                                  f"expects {list(minfo['channels'])} (give --robot or --reference)")
    mid = minfo.get("layout_id")
    if mid is not None and rb.layout_id is not None and mid != rb.layout_id:
        raise LayoutMismatchError(f"the model was trained on sensor layout {mid!r}; the reference robot "
                                  f"{rb.name!r} has {rb.layout_id!r} (give --robot, or --reference)")


def reference_rest(rb: Any) -> np.ndarray:
    """(C,) float64 counts: the noise-free steady rest level (zero pressure, no payload) of the
    build ``rb`` (a :class:`softsense.robots.Robot`)."""
    from softsense.synth.episode import static_response

    st = static_response(rb, np.zeros((1, rb.n_chambers)))
    return np.asarray(st.counts[0], np.float64)


def recorded_rest_reference(minfo: Mapping[str, Any], channels: Sequence[str],
                            path: str | Path = "model.json") -> tuple[np.ndarray, dict[str, Any]] | None:
    """The rest levels a model's training inputs were calibrated onto: (C,) float64 counts in the
    order of ``channels`` and the record (model.json ``training.rest_calibration``, written by
    ``softsense train`` on a rest-calibrated dataset), or None when the model has none.
    :class:`FormatError` naming ``path`` on a malformed record."""
    rec = (minfo.get("training") or {}).get("rest_calibration") if isinstance(minfo.get("training"), Mapping) else None
    if rec is None:
        return None
    names = rec.get("channels") if isinstance(rec, Mapping) else None
    vals = rec.get("reference_rest_levels") if isinstance(rec, Mapping) else None
    ok = (isinstance(names, list) and isinstance(vals, list) and len(names) == len(vals)
          and sorted(str(n) for n in names) == sorted(channels)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0
                  for v in vals))
    if not ok:
        raise FormatError(path, "training.rest_calibration.reference_rest_levels is not one positive count per "
                          "channel", expected=f"reference_rest_levels for the channels {list(channels)}")
    by = dict(zip((str(n) for n in names), (float(v) for v in vals)))
    return np.array([by[c] for c in channels], dtype=np.float64), dict(rec)


def reference_guided(rb: Any, durations: np.ndarray, pressures: np.ndarray, rate: float = 100.0) -> np.ndarray:
    """(T, C) float64 counts of the sequence on ``rb``: each step's noise-free static reading,
    repeated for its duration at ``rate`` (quantile matching needs the time shares only)."""
    from softsense.synth.episode import static_response

    st = static_response(rb, pressures)
    if not st.converged.all():
        bad = [i for i, ok in enumerate(st.converged) if not ok]
        raise ConfigError(f"the reference robot does not reach equilibrium at steps {bad} of the sequence")
    reps = np.maximum(1, np.round(np.asarray(durations) * rate).astype(int))
    return np.repeat(np.asarray(st.counts, np.float64), reps, axis=0)


# ----------------------------------------------------------------------------- the model directory


def _sha(path: Path) -> str:
    from softsense.modelfile.format import sha256_file

    return sha256_file(path)


def calibrate_model_dir(model_dir: str | Path, out: str | Path, record: Mapping[str, Any]) -> Path:
    """Write ``out``: the model directory ``model_dir`` (weights, model.onnx) with model.json's
    ``input_calibration`` set to ``record`` (checked), atomically (nothing on failure). The
    training metrics move to ``metrics.before_input_calibration`` (they were measured without it)."""
    from softsense.modelfile import read_model, write_model_dir

    mf = read_model(model_dir)
    info = {k: v for k, v in mf.info.items() if k != "files"}
    if mf.info.get("input_calibration") is not None:
        log.info("%s already has an input calibration: replaced (the new one maps raw counts onto the reference)",
                 model_dir)
    info["input_calibration"] = dict(record)
    # the training metrics were measured on the (simulated) data without this calibration
    if info.get("metrics") and "before_input_calibration" not in info["metrics"]:
        info["metrics"] = {"before_input_calibration": info["metrics"]}
    extra = None
    if mf.onnx_path is not None:
        data = Path(mf.onnx_path).read_bytes()  # the uncalibrated net: the calibration is applied in front
        extra = {"onnx": lambda p: bool(p.write_bytes(data) or True)}
    return write_model_dir(out, info, mf.arrays, extra=extra)


# ----------------------------------------------------------------------------- commands


def _overrides(args: argparse.Namespace) -> list[dict[str, Any]] | None:
    from softsense.config import load_config_file, parse_sets

    layers: list[dict[str, Any]] = []
    if getattr(args, "config", None):
        layers.append(load_config_file(args.config))
    if getattr(args, "sets", None):
        layers.append(parse_sets(args.sets))
    return layers or None


def _add_robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="reference robot (asset name or TOML; default: the model's robot)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override one value of the reference robot's config (repeatable)")
    p.add_argument("--config", default=None, help="TOML/JSON file of overrides of the reference robot")


def configure_calibrate_input(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL_DIR", help="trained (simulation) model directory")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--rest", metavar="RECORDING",
                   help="rest recording of the real robot (~3 s, zero pressure, no payload): a sensor log "
                        "('live --record'), Nexus CSV or C3D")
    g.add_argument("--guided", metavar="RECORDING",
                   help="recording of the guided sequence (--sequence) played on the real robot")
    p.add_argument("--sequence", metavar="SEQ.csv", help="the sequence played ('softsense calibration-sequence')")
    p.add_argument("--reference", metavar="RECORDING", default=None,
                   help="the reference build's recording instead of simulating it (rest: a simulated rest "
                        "recording; guided: the sequence on the reference build)")
    _add_robot_args(p)
    p.add_argument("--out", required=True, metavar="MODEL_CAL", help="calibrated model directory to write")


def run_calibrate_input(args: argparse.Namespace) -> int:
    from softsense import __version__
    from softsense._io import check_output_dir
    from softsense.learn.calibration import LogRCalibration, rest_levels
    from softsense.modelfile import read_info
    from softsense.modelfile.calibration import DEFAULT_FULL_SCALE

    model, out = Path(args.model), Path(args.out)
    minfo = read_info(model)
    if out.resolve() == model.resolve():
        raise ConfigError(f"--out {out} is MODEL_DIR: write the calibrated model to a new directory "
                          "(keep the uncalibrated one)")
    check_output_dir(out)
    if args.guided and not args.sequence:
        raise ConfigError("--guided needs --sequence SEQ.csv (the sequence that was played)")
    if args.rest and args.sequence:
        raise ConfigError("--sequence goes with --guided, not with --rest")
    channels = tuple(minfo["channels"])
    fs = DEFAULT_FULL_SCALE
    units = set(minfo.get("channel_units", ["counts"]))
    if units != {"counts"}:
        raise ConfigError(f"{model}: input calibration works on ADC counts; the model's channels are in {sorted(units)}")
    source: dict[str, Any] = {"tool": "softsense calibrate-input", "softsense_version": __version__,
                              "model": str(model)}
    # everything about the user's files is checked before the (slower) reference simulation
    if args.rest:
        rec = read_recording(args.rest, channels)
        check_rest(rec, channels, fs)
        real = rest_levels(rec.counts)
        sat = saturated_channels(real, channels, fs)
        source.update(method="rest", rest=str(rec.path), rest_sha256=_sha(rec.path), rest_s=round(rec.duration_s, 3),
                      rest_levels_real=real.round(3).tolist())
        if args.reference:
            ref_rec = read_recording(args.reference, channels)
            check_rest(ref_rec, channels, fs, "reference rest recording")
            ref = rest_levels(ref_rec.counts)
            source.update(reference=str(ref_rec.path), reference_sha256=_sha(ref_rec.path))
        else:
            recorded = recorded_rest_reference(minfo, channels, model / "model.json")
            explicit = bool(args.robot or args.sets or args.config)
            if recorded is not None and not explicit:  # the level the training inputs were mapped onto
                ref, rrec = recorded
                source.update(reference="the model's training reference: model.json training.rest_calibration "
                                        "reference_rest_levels (the nominal build's simulated rest levels)",
                              reference_nominal_seed=rrec.get("nominal_seed"),
                              reference_duration_s=rrec.get("duration_s"))
            else:
                if recorded is not None:
                    echo("warning: the model was trained on inputs rest-calibrated onto its recorded reference "
                         "(model.json training.rest_calibration); --robot/--set/--config simulate another one",
                         err=True)
                rb = _robot(args.robot or minfo["robot"], _overrides(args))
                _check_robot(rb, minfo)
                ref = reference_rest(rb)
                source.update(reference=f"simulated rest of the nominal {rb.name} (layout {rb.layout_id})")
        sat = sorted(set(sat) | set(saturated_channels(ref, channels, fs)), key=channels.index)
        cal = LogRCalibration.fit_rest(real, ref, channels, full_scale=fs)
        source["rest_levels_reference"] = np.asarray(ref).round(3).tolist()
    else:
        rec = read_recording(args.guided, channels)
        rb = None
        if not args.reference:
            rb = _robot(args.robot or minfo["robot"], _overrides(args))
            _check_robot(rb, minfo)
        durs, pres = read_sequence(args.sequence, None if rb is None else rb.n_chambers)
        if rb is not None:
            pmax = float(rb.actuation.pressure_max)
            if pres.min() < 0 or pres.max() > pmax * (1 + 1e-9):
                raise FormatError(args.sequence, f"pressures {pres.min() / 1e3:g} .. {pres.max() / 1e3:g} kPa",
                                  expected=f"0 .. {pmax / 1e3:g} kPa, the working range of {rb.name}")
        if rec.duration_s < 0.5 * float(durs.sum()):
            raise FormatError(rec.path, f"{rec.duration_s:.1f} s of samples for a {float(durs.sum()):g} s sequence",
                              expected="a recording of the whole sequence")
        source.update(method="guided", guided=str(rec.path), guided_sha256=_sha(rec.path),
                      sequence=str(args.sequence), sequence_sha256=_sha(Path(args.sequence)),
                      guided_s=round(rec.duration_s, 3))
        if args.reference:
            ref_counts = read_recording(args.reference, channels).counts
            source.update(reference=str(args.reference), reference_sha256=_sha(Path(args.reference)))
        else:
            ref_counts = reference_guided(rb, durs, pres)
            source.update(reference=f"the sequence simulated on the nominal {rb.name} (layout {rb.layout_id}), "
                                    "static equilibria")
        sat = sorted(set(saturated_channels(np.median(rec.counts, 0), channels, fs))
                     | set(saturated_channels(np.median(ref_counts, 0), channels, fs)), key=channels.index)
        cal = LogRCalibration.fit_guided(rec.counts, ref_counts, channels, full_scale=fs)
        lo, hi = GUIDED_GAIN_RANGE
        bad = [(c, g) for c, g in zip(channels, cal.gain) if c not in sat and not lo <= g <= hi]
        if bad:
            c, g = bad[0]
            raise FormatError(rec.path, f"the guided fit gives channel {c} a gain of {g:.3g} in u: the recording "
                              "does not follow the sequence", expected=f"gains in [{lo:g}, {hi:g}]")
    for c in sat:
        echo(f"warning: channel {c} is saturated in the recording or the reference: left uncalibrated", err=True)
    cal = cal.with_identity(sat)
    record = cal.to_record(uncalibrated=sat, source=source)
    calibrate_model_dir(model, out, record)
    off = np.asarray(cal.offset)
    echo(f"{cal.method} calibration of {len(channels) - len(sat)} of {len(channels)} channels: offsets in u "
         f"{off.min():+.3f} .. {off.max():+.3f}" + (f", gains {min(cal.gain):.3f} .. {max(cal.gain):.3f}"
                                                    if cal.method == "guided" else ""))
    echo(f"wrote {out}")
    return 0


def configure_calibration_sequence(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL_DIR", nargs="?", default=None,
                   help="model directory (its robot); or give --robot")
    _add_robot_args(p)
    p.add_argument("--hold", type=float, default=3.0, help="seconds each pressure step is held (default 3)")
    p.add_argument("--rest-time", type=float, default=3.0, help="seconds at rest between chambers (default 3)")
    p.add_argument("--levels", default="0.25,0.5,0.75,1",
                   help="fractions of the working pressure per chamber (default 0.25,0.5,0.75,1)")
    p.add_argument("--out", required=True, metavar="SEQ.csv", help="sequence CSV to write")


def run_calibration_sequence(args: argparse.Namespace) -> int:
    from softsense._io import check_output_file
    from softsense.modelfile import read_info

    check_output_file(args.out)
    minfo = read_info(args.model) if args.model else None
    name = args.robot or (minfo["robot"] if minfo else None)
    if name is None:
        raise ConfigError("give MODEL_DIR or --robot")
    rb = _robot(name, _overrides(args))
    if minfo is not None:
        _check_robot(rb, minfo)
    try:
        levels = [float(v) for v in str(args.levels).split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--levels must be comma-separated fractions, got {args.levels!r}") from None
    durs, pres = guided_sequence(rb.n_chambers, float(rb.actuation.pressure_max), hold_s=args.hold,
                                 rest_s=args.rest_time, levels=levels)
    write_sequence(args.out, durs, pres, robot=rb.name, layout_id=rb.layout_id)
    echo(f"wrote {args.out}: {len(durs)} steps, {float(durs.sum()):g} s, up to "
         f"{float(pres.max()) / 1e3:g} kPa ({rb.name}, {rb.n_chambers} chambers)")
    return 0
