"""Training datasets from captures: shape targets, sensor windows, episode splits.

:func:`build_dataset` turns captures (synthetic or Vicon) into the HDF5 dataset layout of
``docs/architecture.md``:

1. shape targets per marker frame (joint: R, T of the top triangle relative to the bottom one;
   membrane: Bezier control points of the 7 x 7 marker grid, robot frame);
2. the W most recent sensor samples of the LDR device (``"softsense LDR"``) per marker frame;
3. frames whose markers cannot be fitted, or that lack a full window, are dropped (counted per
   episode in the :class:`DatasetReport`);
4. the split is by episode, never by frame: captures whose metadata says ``sequence ==
   "test"`` (``softsense simulate --sequence test``) and captures passed as ``test`` form the
   test split; the other captures are shuffled (seeded) into train and validation. A single
   non-test capture is cut into contiguous time blocks that become the episodes (frames whose
   sensor window would reach into the previous block are dropped, so no sensor sample is
   shared between a training and a validation frame).
5. rest calibration (``rest_calibrate``): captures of ``softsense simulate --randomize``
   record the rest levels of their own drawn build and of the nominal build (metadata
   ``rest_levels``, :mod:`softsense.synth.rest`); each such capture's LDR counts are mapped,
   before windowing, by the rest calibration (:meth:`softsense.learn.calibration.LogRCalibration.fit_rest`:
   a per-channel offset in ``u = ln(N / c - 1)``) that puts its rest level onto the nominal
   one, as the sim-to-real study does. The dataset's provenance records it
   (``rest_calibration``: the reference levels and every episode's offsets), and
   ``softsense train`` copies the reference into model.json (:func:`rest_calibration_record`).

The module also holds the small adapters the rest of ``softsense.learn`` uses to read datasets
and model directories, and the LDR channel subsets of the sensor studies.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from softsense.shape.layout import MarkerLayout
from softsense.capture.dataset import Dataset, DatasetInfo, Episode, SplitArrays, read_dataset
from softsense.capture.types import SENSOR_DEVICE, Capture
from softsense.capture.windows import sensor_windows
from softsense.errors import ConfigError, FormatError, LayoutMismatchError
from softsense.provenance import provenance
from softsense.targets import parse_grid

__all__ = [
    "EpisodeReport",
    "DatasetReport",
    "ShapeTargets",
    "build_dataset",
    "capture_targets",
    "parse_grid",
    "ldr_names",
    "ldr_subsets",
    "select_channels",
    "split_arrays",
    "as_dataset",
    "as_model",
    "dataset_uv",
    "check_model_dataset",
    "thin_indices",
    "NamedSplit",
    "REST_CALIBRATION_KEY",
    "episode_rest_calibration",
    "rest_calibration_record",
]

#: key of the rest calibration record in a dataset's provenance and in model.json
REST_CALIBRATION_KEY = "rest_calibration"

log = logging.getLogger(__name__)



# ----------------------------------------------------------------------------- reports


class EpisodeReport(NamedTuple):
    """What happened to one episode's frames.

    name : episode name in the dataset; source : the capture it came from; split : train |
    val | test; sequence : the capture's ``sequence`` metadata ("" if none); n_frames :
    marker frames of the episode before dropping; n_kept : frames in the dataset;
    n_dropped_fit : frames whose markers could not be fitted (missing / degenerate);
    n_dropped_window : frames without a full sensor window; n_dropped_boundary : frames
    whose window reaches into the previous time block (single-capture block split only);
    fit_rms_mm : mean RMS fitting residual of the kept frames, mm (NaN if none)
    """

    name: str
    source: str
    split: str
    sequence: str
    n_frames: int
    n_kept: int
    n_dropped_fit: int
    n_dropped_window: int
    n_dropped_boundary: int
    fit_rms_mm: float

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_fit + self.n_dropped_window + self.n_dropped_boundary


class DatasetReport(NamedTuple):
    """Per-episode accounting of :func:`build_dataset` plus notes (e.g. how the split was made)."""

    episodes: tuple[EpisodeReport, ...]
    notes: tuple[str, ...]

    def split_sizes(self) -> dict[str, int]:
        """Frames per split."""
        out = {"train": 0, "val": 0, "test": 0}
        for e in self.episodes:
            out[e.split] += e.n_kept
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": [dict(e._asdict(), n_dropped=e.n_dropped) for e in self.episodes],
                "notes": list(self.notes), "split_sizes": self.split_sizes()}

    def lines(self) -> list[str]:
        """Human-readable table rows (for the CLI)."""
        rows = [f"{'episode':<28} {'split':<5} {'frames':>7} {'kept':>7} {'no-fit':>6} {'no-win':>6} "
                f"{'bound':>5} {'fit rms mm':>10}  source"]
        for e in self.episodes:
            rows.append(f"{e.name:<28} {e.split:<5} {e.n_frames:>7} {e.n_kept:>7} {e.n_dropped_fit:>6} "
                        f"{e.n_dropped_window:>6} {e.n_dropped_boundary:>5} {e.fit_rms_mm:>10.3f}  {e.source}")
        s = self.split_sizes()
        rows.append(f"frames per split: train {s['train']}, val {s['val']}, test {s['test']}")
        rows.extend(f"note: {n}" for n in self.notes)
        return rows


# ----------------------------------------------------------------------------- targets


class ShapeTargets(NamedTuple):
    """Shape targets of every marker frame of one capture.

    y : (T, D) float64 targets, SI, robot frame (NaN rows where not ``ok``)
    ok : (T,) bool, the frame's markers could be fitted
    markers : (T, M, 3) float64, metres, robot frame: joint the 6 triangle markers (B1..B3,
        T1..T3), membrane the grid markers; NaN where missing
    marker_names : M full names (``subject:marker``)
    uv : (M, 2) float64 membrane marker parameters, None for the joint
    rms : (T,) float64, metres, RMS fitting residual per frame (NaN where not ok)
    target_names : D names
    """

    y: np.ndarray
    ok: np.ndarray
    markers: np.ndarray
    marker_names: tuple[str, ...]
    uv: np.ndarray | None
    rms: np.ndarray
    target_names: tuple[str, ...]




def capture_targets(capture: Capture, layout: MarkerLayout, grid: tuple[int, int] = (5, 5)) -> ShapeTargets:
    """Shape targets of a capture's marker frames (robot frame, SI).

    joint: robot frame from the bottom triangle (origin at its centroid, z up towards the top
    triangle, y towards the layout's ``frame_y_marker``); ``y = [R row-major, T]`` with
    ``top_i ~ R bottom_i + T`` (Horn fit). membrane: robot frame from the frame markers;
    ``y`` = least-squares Bezier control points of the grid markers at their nominal (u, v).

    Raises :class:`LayoutMismatchError` when the capture lacks the layout's markers.
    """
    from softsense import targets as _targets

    if capture.markers is None:
        raise LayoutMismatchError(f"{capture.source or 'capture'}: has no marker trajectories")
    tg = _targets.compute_targets(capture, layout, grid=tuple(grid))
    uv = getattr(tg, "uv", None)
    y = _targets.targets_to_vector(tg)
    ok = np.asarray(tg.ok, dtype=bool) & np.isfinite(y).all(axis=1)
    names = tuple(f"{layout.subject}:{n}" for n in tg.marker_names)
    tnames = _targets.target_names(layout, tuple(grid))
    return ShapeTargets(y, ok, np.asarray(tg.markers, dtype=np.float64), names, uv,
                        np.where(ok, tg.rms, np.nan), tuple(tnames))


# ----------------------------------------------------------------------------- dataset


def _source(c: Capture, i: int) -> str:
    return str(c.source) if c.source else f"capture{i}"


def _stem(src: str) -> str:
    name = Path(src).name
    for suf in (".softsense.json", ".csv", ".c3d", ".h5", ".hdf5"):
        if name.lower().endswith(suf):
            name = name[: -len(suf)]
    keep = "".join(ch if (ch.isalnum() or ch in "-_.") else "_" for ch in name)
    return keep or "capture"


def _sensors(c: Capture, src: str):
    s = c.sensors
    if s is None:
        raise LayoutMismatchError(f"{src}: has no {SENSOR_DEVICE!r} device (LDR channels)")
    return s


def _levels(rec: Mapping[str, Any], key: str, channels: Sequence[str], src: str) -> np.ndarray:
    """(C,) float64 counts ``rec[key]`` in the order of ``channels`` (the record's own channel
    names map them); ConfigError naming ``src`` on a malformed record."""
    names = rec.get("channels")
    vals = rec.get(key)
    ok = (isinstance(names, list) and isinstance(vals, list) and len(names) == len(vals)
          and sorted(str(n) for n in names) == sorted(channels)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in vals))
    if not ok:
        raise ConfigError(f"{src}: metadata rest_levels.{key} is not one finite count per LDR channel "
                          f"{list(channels)} (expected the record 'softsense simulate --randomize' writes)")
    by = dict(zip((str(n) for n in names), (float(v) for v in vals)))
    return np.array([by[c] for c in channels], dtype=np.float64)


def episode_rest_calibration(rest: Mapping[str, Any], reference: np.ndarray, channels: Sequence[str],
                             src: str = "capture") -> tuple[Any, list[str]]:
    """The rest calibration of one capture onto ``reference``.

    rest : the capture's ``rest_levels`` metadata record; reference : (C,) float64 counts,
    the reference rest levels in the order of ``channels``. Returns the
    :class:`~softsense.learn.calibration.LogRCalibration` (offset per channel in ``u``) and the
    channels left at the identity because the episode's or the reference's rest level is
    saturated (no calibration information; as ``softsense calibrate-input`` does).
    """
    from softsense.learn.calibrate_commands import saturated_channels
    from softsense.learn.calibration import DEFAULT_FULL_SCALE, LogRCalibration

    lv = _levels(rest, "episode", channels, src)
    cal = LogRCalibration.fit_rest(lv, reference, channels, full_scale=DEFAULT_FULL_SCALE)
    sat = sorted(set(saturated_channels(lv, channels, DEFAULT_FULL_SCALE))
                 | set(saturated_channels(reference, channels, DEFAULT_FULL_SCALE)), key=list(channels).index)
    return cal.with_identity(sat), sat


def _rest_plan(items: Sequence[tuple[Capture, str, bool]], channels: Sequence[str], mode: bool | None
               ) -> tuple[np.ndarray | None, dict[str, Any] | None]:
    """Whether to rest-calibrate (``mode``: True, False, None = when every capture records its
    rest levels) and the reference: (C,) nominal levels every capture must agree on."""
    recs = [c.metadata.get("rest_levels") for c, _, _ in items]
    have = [isinstance(r, Mapping) for r in recs]
    if mode is False or (mode is None and not any(have)):
        return None, None
    if not all(have):
        src = next(src for (_, src, _), h in zip(items, have) if not h)
        if mode is None:
            raise ConfigError(f"{src} records no rest levels but other captures do ('softsense simulate --randomize' "
                              "records them): give --rest-calibrate off to use raw counts for all, or leave out "
                              "the captures without rest levels")
        raise ConfigError(f"--rest-calibrate: {src} records no rest levels (metadata rest_levels, written by "
                          "'softsense simulate --randomize')")
    ref = None
    ref_src = ""
    for (c, src, _), rec in zip(items, recs):
        nom = _levels(rec, "nominal", channels, src)
        if ref is None:
            ref, ref_src, ref_rec = nom, src, rec
        elif np.max(np.abs(nom - ref)) > 1e-6:
            j = int(np.argmax(np.abs(nom - ref)))
            raise ConfigError(f"{src} records nominal rest level {nom[j]:g} counts on {channels[j]}, {ref_src} "
                              f"{ref[j]:g}: the captures were simulated from different nominal builds; a dataset "
                              "is calibrated onto one reference (simulate them with the same config, or give "
                              "--rest-calibrate off)")
    meta = {"duration_s": ref_rec.get("duration_s"), "nominal_seed": ref_rec.get("nominal_seed"),
            "statistic": ref_rec.get("statistic", "median")}
    return ref, meta


def rest_calibration_record(dinfo: DatasetInfo, channels: Sequence[str] | None = None) -> dict[str, Any] | None:
    """The model.json record of a model trained on a rest-calibrated dataset (None when the
    dataset is not rest-calibrated): ``inputs`` ("rest-calibrated counts"), ``method`` ("rest"),
    ``channels`` (the model's, a subset of the dataset's in the model's order),
    ``reference_rest_levels`` ((C,) counts the training inputs' rest levels were mapped onto:
    the level ``softsense calibrate-input --rest`` maps a real build onto), ``full_scale``,
    ``duration_s``, ``nominal_seed``, ``statistic``."""
    rec = (dinfo.provenance or {}).get(REST_CALIBRATION_KEY)
    if not isinstance(rec, Mapping):
        return None
    chans = list(channels) if channels is not None else list(dinfo.channels)
    by = dict(zip(rec["channels"], rec["reference_rest_levels"]))
    missing = [c for c in chans if c not in by]
    if missing:
        raise LayoutMismatchError(f"channels {missing} are not in the dataset's rest calibration record")
    return {"inputs": "rest-calibrated counts", "method": "rest", "channels": chans,
            "reference_rest_levels": [float(by[c]) for c in chans], "full_scale": float(rec["full_scale"]),
            "duration_s": rec.get("duration_s"), "nominal_seed": rec.get("nominal_seed"),
            "statistic": rec.get("statistic", "median"), "reference": rec.get("reference")}


def build_dataset(captures: Sequence[Capture], *, robot: str = "joint", grid: Sequence[int] | str = (5, 5),
                  window: int = 10, test: Sequence[Capture] = (), val_fraction: float = 0.2, seed: int = 0,
                  blocks: int = 10, lenient: bool = False, rest_calibrate: bool | None = None
                  ) -> tuple[DatasetInfo, list[Episode], DatasetReport]:
    """Shape targets + sensor windows of captures, split by episode.

    Parameters
    ----------
    captures : captures for training/validation (those with metadata ``sequence == "test"``
        go to the test split)
    robot : ``"joint"`` or ``"membrane"`` (or a robot TOML path); captures whose metadata
        names another robot are refused (:class:`LayoutMismatchError`)
    grid : Bezier control grid (m + 1, n + 1) for the membrane (``"5x5"`` accepted); ignored
        for the joint
    window : W sensor samples per frame (the newest at or before the marker frame time)
    test : further captures that form the test split
    val_fraction : fraction of the non-test episodes used for validation (0 for none)
    seed : seed of the train/validation shuffle
    blocks : number of contiguous time blocks a single non-test capture is cut into
    lenient : implausible LDR rows / marker frames (see :mod:`softsense.capture.validate`) are
        dropped and counted in the report's notes instead of raising :class:`FormatError`
    rest_calibrate : map each capture's LDR counts, before windowing, from its recorded rest
        level onto the recorded nominal one (metadata ``rest_levels`` of ``softsense simulate
        --randomize``; every capture must agree on the nominal levels). None (default): when
        every capture records rest levels (none recording them: raw counts; some: ConfigError);
        True: required of every capture; False: raw counts

    Returns
    -------
    (DatasetInfo, list[Episode], DatasetReport), ready for
    :func:`softsense.capture.dataset.write_dataset`.

    Raises
    ------
    LayoutMismatchError : captures with differing LDR channel lists, rates, or missing markers
    ConfigError : bad parameters, or no frame survives
    """
    from softsense.robots import marker_layout

    layout = robot if isinstance(robot, MarkerLayout) else marker_layout(robot)
    kind = layout.robot
    # what the dataset (and the models trained on it) record as their robot: the asset name a
    # user can load again (``gripper``), else the kind (a robot given by path or by layout)
    robot_label = str(robot) if isinstance(robot, str) and "/" not in robot and not robot.endswith(".toml") else kind
    target_type = layout.target_type
    g = parse_grid(grid) if target_type == "bezier" else (0, 0)
    if int(window) < 1:
        raise ConfigError(f"window must be >= 1, got {window}")
    window = int(window)
    if not 0.0 <= float(val_fraction) < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if blocks < 2:
        raise ConfigError("blocks must be >= 2")
    items: list[tuple[Capture, str, bool]] = []
    for i, c in enumerate(captures):
        items.append((c, _source(c, i), str(c.metadata.get("sequence", "")) == "test"))
    for j, c in enumerate(test):
        items.append((c, _source(c, len(captures) + j), True))
    if not items:
        raise ConfigError("no captures given")

    # layout checks: one channel list, one sensor rate, one marker rate, one robot
    ref_ch = ref_units = None
    ref_rate = ref_mrate = None
    for c, src, _ in items:
        md_robot = c.metadata.get("robot")
        if md_robot is not None and str(md_robot) not in (kind, str(robot)):
            raise LayoutMismatchError(f"{src}: capture of robot {md_robot!r}, dataset for {kind!r}")
        s = _sensors(c, src)
        if c.markers is None:
            raise LayoutMismatchError(f"{src}: has no marker trajectories")
        if ref_ch is None:
            ref_ch, ref_units, ref_rate, ref_mrate = s.channels, s.units, s.rate, c.markers.rate
            ref_src = src
        elif s.channels != ref_ch:
            raise LayoutMismatchError(f"{src}: LDR channels {list(s.channels)} differ from {ref_src}'s "
                                      f"{list(ref_ch)}")
        elif s.rate != ref_rate or c.markers.rate != ref_mrate:
            raise LayoutMismatchError(f"{src}: rates (sensor {s.rate} Hz, markers {c.markers.rate} Hz) differ "
                                      f"from {ref_src}'s ({ref_rate} Hz, {ref_mrate} Hz)")

    notes: list[str] = []
    # --- ingestion plausibility (softsense.capture.validate): FormatError, or drop and count ---
    from softsense.capture.validate import validate_capture

    for k, (c, src, is_t) in enumerate(items):
        c, vrep = validate_capture(c, lenient=lenient, window=window, source=src, markers=layout.full_names())
        items[k] = (c, src, is_t)
        if vrep.bad_sensor_rows or vrep.dropped_frames:
            notes.append(vrep.note())
    # --- end of ingestion plausibility ---
    rest_ref, rest_meta = _rest_plan(items, tuple(ref_ch), rest_calibrate)
    if rest_ref is not None and set(ref_units) != {"counts"}:
        raise ConfigError(f"rest calibration works on ADC counts; the LDR channels are in {sorted(set(ref_units))}")
    rng = np.random.default_rng(seed)
    non_test = [k for k, (_, _, is_t) in enumerate(items) if not is_t]
    # split assignment per item: list of (start, stop, split) marker-row blocks
    plans: dict[int, list[tuple[int, int, str]]] = {}
    for k, (c, src, is_t) in enumerate(items):
        if is_t:
            plans[k] = [(0, c.markers.n_frames, "test")]
    if len(non_test) == 1 and val_fraction == 0:
        k = non_test[0]
        plans[k] = [(0, items[k][0].markers.n_frames, "train")]
        notes.append("one non-test capture and val_fraction = 0: no validation split")
    elif len(non_test) == 1:
        k = non_test[0]
        n = items[k][0].markers.n_frames
        nb = min(blocks, max(1, n))
        edges = np.linspace(0, n, nb + 1).round().astype(int)
        n_val = 0 if val_fraction == 0 or nb < 2 else min(nb - 1, max(1, round(val_fraction * nb)))
        val_blocks = set(rng.choice(nb, size=n_val, replace=False).tolist()) if n_val else set()
        plans[k] = [(int(edges[b]), int(edges[b + 1]), "val" if b in val_blocks else "train") for b in range(nb)]
        notes.append(f"only one non-test capture ({items[k][1]}): split into {nb} contiguous time blocks as "
                     f"episodes, {n_val} for validation (blocks {sorted(val_blocks)})")
    elif non_test:
        n = len(non_test)
        n_val = 0 if val_fraction == 0 else min(n - 1, max(1, round(val_fraction * n)))
        order = rng.permutation(n)
        val_set = {non_test[i] for i in order[:n_val]}
        for k in non_test:
            plans[k] = [(0, items[k][0].markers.n_frames, "val" if k in val_set else "train")]
        notes.append(f"{n} non-test captures: {n - n_val} for training, {n_val} for validation (by capture)")
    if not non_test:
        notes.append("all captures are test captures: the dataset has no training split")

    episodes: list[Episode] = []
    reports: list[EpisodeReport] = []
    uv = None
    marker_names: tuple[str, ...] = ()
    tnames: tuple[str, ...] = ()
    used_names: set[str] = set()
    rest_eps: list[dict[str, Any]] = []
    for k, (c, src, _) in enumerate(items):
        tg = capture_targets(c, layout, g)
        uv, marker_names, tnames = tg.uv, tg.marker_names, tg.target_names
        s = _sensors(c, src)
        times = c.markers.times
        samples = s.samples
        if rest_ref is not None:  # elementwise, so the same before or after windowing; NaN stays NaN
            cal, sat = episode_rest_calibration(c.metadata["rest_levels"], rest_ref, tuple(ref_ch), src)
            samples = cal.transform(samples).astype(np.float64)
            rest_eps.append({"source": src, "offset": [round(v, 6) for v in cal.offset], "uncalibrated": sat})
        win = sensor_windows(samples, s.t0, s.rate, times, window)
        blocks_k = plans[k]
        for b, (lo, hi, split) in enumerate(blocks_k):
            sl = slice(lo, hi)
            ok_fit = tg.ok[sl]
            ok_win = win.valid[sl]
            boundary = np.zeros(hi - lo, dtype=bool)
            if b > 0:
                # the window's oldest sample must be at or after the block's first frame time
                first_sample = (win.last_index[sl] - (window - 1)) / s.rate + s.t0
                boundary = first_sample < times[lo] - 1e-9
            keep = ok_fit & ok_win & ~boundary
            base = f"{k:03d}_{_stem(src)}" + (f"_b{b:02d}" if len(blocks_k) > 1 else "")
            name = base
            while name in used_names:
                name += "_"
            used_names.add(name)
            idx = np.flatnonzero(keep) + lo
            rms = tg.rms[idx]
            reports.append(EpisodeReport(
                name=name, source=src, split=split, sequence=str(c.metadata.get("sequence", "")),
                n_frames=hi - lo, n_kept=int(idx.size), n_dropped_fit=int((~ok_fit).sum()),
                n_dropped_window=int((ok_fit & ~ok_win).sum()),
                n_dropped_boundary=int((ok_fit & ok_win & boundary).sum()),
                fit_rms_mm=float(1e3 * rms.mean()) if rms.size else float("nan")))
            episodes.append(Episode(name=name, split=split, x=win.x[idx], y=tg.y[idx], t=times[idx],
                                    markers=tg.markers[idx], source=src,
                                    sequence=str(c.metadata.get("sequence", "")),
                                    n_dropped=int(hi - lo - idx.size)))
    if sum(len(e.t) for e in episodes) == 0:
        raise ConfigError("no frame has both a fitted shape and a full sensor window")
    rest_rec = None
    if rest_ref is not None:
        from softsense.learn.calibration import DEFAULT_FULL_SCALE

        rest_rec = {"method": "rest", "channels": list(ref_ch), "reference_rest_levels": rest_ref.tolist(),
                    "full_scale": DEFAULT_FULL_SCALE, **rest_meta,
                    "reference": "the nominal build's simulated rest levels recorded by the captures",
                    "domain": "u = ln(N / counts - 1); u_cal = u + offset", "episodes": rest_eps}
        notes.append(f"rest-calibrated: {len(rest_eps)} capture(s) mapped onto the nominal rest levels "
                     f"(offsets in u {min(min(e['offset']) for e in rest_eps):+.3f} .. "
                     f"{max(max(e['offset']) for e in rest_eps):+.3f})")
    report = DatasetReport(tuple(reports), tuple(notes))
    config = {"robot": robot_label, "grid": list(g), "window": window, "val_fraction": float(val_fraction),
              "seed": int(seed), "blocks": int(blocks), "rest_calibrate": rest_ref is not None,
              "sources": [src for _, src, _ in items], "test_sources": [src for _, src, t in items if t]}
    layout_ids = sorted({str(c.metadata["layout_id"]) for c, _, _ in items if "layout_id" in c.metadata})
    info = DatasetInfo(
        robot=robot_label, target_type=target_type, grid=g, window=window, sensor_rate=float(ref_rate),
        marker_rate=float(ref_mrate), channels=tuple(ref_ch), channel_units=tuple(ref_units),
        target_names=tuple(tnames), marker_names=tuple(marker_names), uv=uv,
        provenance=provenance(tool="softsense dataset", config=config, seed=int(seed),
                              layout_ids=layout_ids, report=report.to_dict(),
                              **({REST_CALIBRATION_KEY: rest_rec} if rest_rec is not None else {})))
    return info, episodes, report


# ----------------------------------------------------------------------------- channel subsets


def ldr_names(n: int = 12) -> tuple[str, ...]:
    """``LDR01`` .. ``LDRnn``."""
    return tuple(f"LDR{i:02d}" for i in range(1, n + 1))


def ldr_subsets(robot: Any) -> dict[str, tuple[str, ...]]:
    """The paper's sensor-count study: label -> LDR channel names, as the robot's kind defines
    them (:meth:`softsense.robots.RobotKind.channel_subsets`; a robot name, path or Robot).

    membrane (module k = LDR(3k-2)..LDR(3k), four modules): ``1 LDR/module`` (the first of
    each module), ``2 LDRs/module`` (the first two), ``3 LDRs/module`` (all 12).
    joint (bellows k = LDR(4k-3)..LDR(4k), three bellows): ``1 LDR in 1 bellows`` (LDR01),
    ``4 LDRs in 1 bellows`` (LDR01..04), ``4 LDRs in 3 bellows`` (all 12).
    """
    from softsense.robots import load_robot

    return load_robot(robot).channel_subsets()


def select_channels(x: np.ndarray, channels: Sequence[str], use: Sequence[str]) -> np.ndarray:
    """Columns ``use`` of windows ``x`` (N, W, C) whose channels are ``channels``.

    Returns (N, W, len(use)) (a view-free copy only when the order changes).
    :class:`LayoutMismatchError` naming the channels that are absent.
    """
    channels = tuple(channels)
    use = tuple(use)
    if use == channels:
        return x
    missing = [c for c in use if c not in channels]
    if missing:
        raise LayoutMismatchError(f"channels {missing} not in the data; it has {list(channels)}")
    return x[..., [channels.index(c) for c in use]]


# ----------------------------------------------------------------------------- adapters


class NamedSplit(NamedTuple):
    """One split's arrays (:class:`softsense.capture.dataset.SplitArrays`) with episode names.

    x (N, W, C) float32 raw windows; y (N, D) float64; t (N,) s; markers (N, M, 3) m robot
    frame; episode (N,) str episode names
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    markers: np.ndarray
    episode: np.ndarray


def split_arrays(ds: Dataset, split: str) -> NamedSplit:
    """Frames of one split of a dataset, episode names instead of indices."""
    a: SplitArrays = ds.arrays(split)
    names = np.array([e.name for e in ds.episodes] or [""], dtype=str)
    return NamedSplit(a.x, a.y, a.t, a.markers, names[a.episode] if a.episode.size else np.zeros(0, dtype=str))


def as_dataset(dataset: Any) -> Dataset:
    """A :class:`Dataset` from a path or a Dataset (or an ``(info, episodes)`` pair)."""
    if isinstance(dataset, Dataset):
        return dataset
    if isinstance(dataset, (str, Path)):
        return read_dataset(dataset)
    if isinstance(dataset, tuple) and len(dataset) >= 2 and isinstance(dataset[0], DatasetInfo):
        return Dataset(info=dataset[0], episodes=tuple(dataset[1]), path="<memory>")
    raise TypeError(f"not a dataset: {type(dataset).__name__}")


def dataset_uv(ds: Dataset) -> np.ndarray | None:
    """(M, 2) float64 marker (u, v) of a membrane dataset, None for the joint."""
    return None if ds.info.uv is None else np.asarray(ds.info.uv, dtype=np.float64)


def _model_info(est: Any) -> dict[str, Any]:
    for attr in ("info_", "model_info_", "info"):
        v = getattr(est, attr, None)
        if isinstance(v, Mapping):
            return dict(v)
    return {}


def as_model(model: Any) -> tuple[Any, dict[str, Any]]:
    """(estimator, model.json dict) from a model directory path or a fitted estimator."""
    if isinstance(model, (str, Path)):
        import json

        from softsense.learn import modeldir

        path = Path(model)
        if not (path / "model.json").is_file():
            raise FormatError(path, "not a softsense model directory (no model.json)")
        loaded = modeldir.load_model(path)
        est, info = (loaded if isinstance(loaded, tuple) else (loaded, _model_info(loaded)))
        if not info:
            info = json.loads((path / "model.json").read_text())
        info = dict(info)
        info.setdefault("path", str(path))
        return est, info
    if isinstance(model, tuple) and len(model) == 2:
        return model[0], dict(model[1])
    return model, _model_info(model)


def check_model_dataset(est: Any, minfo: Mapping[str, Any], dinfo: DatasetInfo, channels: Sequence[str]) -> None:
    """Refuse a model whose layout does not fit a dataset (:class:`LayoutMismatchError`).

    Checks target type, grid, number of outputs, window length, sensor rate and the channel
    list (``channels``, the dataset columns that will be fed to the model).
    """
    if all(k in minfo for k in ("channels", "window", "sensor_rate")):
        from softsense.learn.modeldir import check_compatible

        check_compatible(dict(minfo), channels=list(channels), window=dinfo.window, sensor_rate=dinfo.sensor_rate,
                         target_type=dinfo.target_type, grid=dinfo.grid if dinfo.target_type == "bezier" else None)
    problems = []
    if "target_type" in minfo and minfo["target_type"] != dinfo.target_type:
        problems.append(f"target type {minfo['target_type']!r} vs {dinfo.target_type!r}")
    if dinfo.target_type == "bezier" and "grid" in minfo and tuple(minfo["grid"]) != tuple(dinfo.grid):
        problems.append(f"grid {tuple(minfo['grid'])} vs {tuple(dinfo.grid)}")
    if "target_names" in minfo and len(minfo["target_names"]) != len(dinfo.target_names):
        problems.append(f"{len(minfo['target_names'])} outputs vs {len(dinfo.target_names)} targets")
    if "window" in minfo and int(minfo["window"]) != int(dinfo.window):
        problems.append(f"window {minfo['window']} vs {dinfo.window}")
    if "sensor_rate" in minfo and float(minfo["sensor_rate"]) != float(dinfo.sensor_rate):
        problems.append(f"sensor rate {minfo['sensor_rate']} Hz vs {dinfo.sensor_rate} Hz")
    if minfo.get("channels") and tuple(minfo["channels"]) != tuple(channels):
        problems.append(f"channels {list(minfo['channels'])} vs {list(channels)}")
    if problems:
        raise LayoutMismatchError("model and dataset do not match: " + "; ".join(problems))


def thin_indices(n: int, max_n: int | None) -> np.ndarray:
    """At most ``max_n`` evenly spaced indices of ``range(n)`` (all when ``max_n`` is None)."""
    if max_n is None or n <= max_n:
        return np.arange(n)
    if max_n < 1:
        raise ConfigError("max frames must be >= 1")
    return np.unique(np.linspace(0, n - 1, int(max_n)).round().astype(np.int64))
