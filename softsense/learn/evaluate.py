"""Evaluation of shape predictions with the paper's metrics.

* joint (``target_type = "rigid"``, ``y = [R row-major (9), T (3) m]``): the predicted 3 x 3
  block is projected onto SO(3) (nearest rotation, :func:`softsense.shape.metrics.project_to_so3`);
  errors are the absolute differences of the intrinsic z-y'-x'' angles (yaw, pitch, roll,
  degrees, wrapped into [0, 180]), the geodesic angle between predicted and captured rotation
  (degrees) and the length of the translation error (mm).
* membrane (``target_type = "bezier"``, ``y`` = control points flattened row-major, m): the
  distance in mm between every captured marker and its (u, v) point on the predicted surface
  (``surface_mm``), and between the predicted and the fitted surface at that (u, v)
  (``pred_vs_fit_mm``, the error the paper's colour maps show).
* marker positions (``target_type = "markers"``, ``y`` = the K moving markers' positions
  flattened row-major, m, robot frame): the distance in mm between every predicted and captured
  moving marker (``marker_mm``, (N, K)).

For reference the *fitting* error of the captured targets is reported too (``fit_mm``):
membrane, the captured marker vs its (u, v) point on the surface fitted to the captured
markers; joint, the residual of the rigid fit ``|top_i - (R bottom_i + T)|`` (mm).

Every summary is :class:`softsense.shape.metrics.ErrorSummary` (mean, std, median, p95, max, n)
over all finite per-frame (and per-marker) values.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from softsense._io import atomic_open, atomic_path
from softsense.errors import ConfigError, FormatError, LayoutMismatchError
from softsense.provenance import provenance, to_json
from softsense.shape.metrics import (
    ErrorSummary,
    project_to_so3,
    rotation_errors_deg,
    summarize_errors,
    surface_error_mm,
    translation_error_mm,
)
from softsense.shape.bezier import bezier_evaluate

__all__ = [
    "RIGID_METRICS",
    "BEZIER_METRICS",
    "MARKERS_METRICS",
    "HEADLINE",
    "EvaluationResult",
    "shape_errors",
    "evaluate_arrays",
    "evaluate_model",
    "save_result",
    "load_result",
]

log = logging.getLogger(__name__)

RESULT_FORMAT = "softsense-evaluation"

#: per-frame error keys of a rigid target, in report order (unit in the name)
RIGID_METRICS = ("yaw_deg", "pitch_deg", "roll_deg", "geodesic_deg", "translation_mm", "fit_mm")
#: per-frame error keys of a Bezier target
BEZIER_METRICS = ("surface_mm", "pred_vs_fit_mm", "fit_mm")
#: per-frame error keys of a marker-position target
MARKERS_METRICS = ("marker_mm",)
#: the metrics a model comparison shows per target type (prediction errors, not fit)
HEADLINE = {"rigid": ("yaw_deg", "pitch_deg", "roll_deg", "translation_mm"), "bezier": ("surface_mm",),
            "markers": ("marker_mm",)}


def _split_rigid(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 12) rigid targets -> R (N, 3, 3) as given (not projected), T (N, 3) metres."""
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != 12:
        raise LayoutMismatchError(f"rigid targets must be (N, 12) [R row-major, T]; got {y.shape}")
    return y[:, :9].reshape(-1, 3, 3), y[:, 9:12]


def _ctrl(y: np.ndarray, grid: Sequence[int]) -> np.ndarray:
    """(N, D) Bezier targets -> (N, m + 1, n + 1, 3) control points."""
    a, b = (int(g) for g in grid)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] != 3 * a * b:
        raise LayoutMismatchError(f"Bezier targets for a {a}x{b} grid must be (N, {3 * a * b}); got {y.shape}")
    return y.reshape(-1, a, b, 3)


def shape_errors(target_type: str, y_pred: np.ndarray, y_true: np.ndarray, *,
                 grid: Sequence[int] = (0, 0), markers: np.ndarray | None = None,
                 uv: np.ndarray | None = None, bottom_top: tuple[Sequence[int], Sequence[int]] | None = None
                 ) -> dict[str, np.ndarray]:
    """Per-frame errors of predicted shape parameters.

    Parameters
    ----------
    target_type : ``"rigid"``, ``"bezier"`` or ``"markers"``
    y_pred : (N, D) float64 predicted targets, SI, robot frame (rigid: R's 9 entries need not be
        a rotation; they are projected onto SO(3) first)
    y_true : (N, D) float64 captured (fitted) targets
    grid : Bezier control grid (m + 1, n + 1); ignored for rigid
    markers : (N, M, 3) float64, metres, robot frame, captured markers (NaN = missing). Bezier:
        the M surface markers whose parameters are ``uv`` (required). Rigid: optional, used for
        the fitting residual with ``bottom_top``.
    uv : (M, 2) float64 marker (u, v) parameters (Bezier)
    bottom_top : rigid only: indices of the bottom and the top markers in ``markers`` (B_i
        corresponds to T_i); without it (or without markers) ``fit_mm`` is absent

    Returns
    -------
    dict of float64 arrays. rigid: ``yaw_deg``, ``pitch_deg``, ``roll_deg``, ``geodesic_deg``,
    ``translation_mm`` each (N,), and ``fit_mm`` (N, 3) when markers are given; bezier:
    ``surface_mm`` (N, M) captured marker to predicted surface, ``fit_mm`` (N, M) captured
    marker to fitted surface, ``pred_vs_fit_mm`` (N, M) predicted to fitted surface at the
    marker's (u, v) (the learning error without the parameterisation error); NaN where a
    marker is missing; markers: ``marker_mm`` (N, K) predicted to captured moving marker.
    """
    y_pred = np.asarray(y_pred, dtype=np.float64)
    y_true = np.asarray(y_true, dtype=np.float64)
    if y_pred.shape != y_true.shape:
        raise LayoutMismatchError(f"predictions {y_pred.shape} and targets {y_true.shape} differ in shape")
    out: dict[str, np.ndarray] = {}
    if target_type == "rigid":
        Rp, Tp = _split_rigid(y_pred)
        Rt, Tt = _split_rigid(y_true)
        rot = rotation_errors_deg(project_to_so3(Rp), Rt)
        out["yaw_deg"], out["pitch_deg"], out["roll_deg"], out["geodesic_deg"] = rot
        out["translation_mm"] = translation_error_mm(Tp, Tt)
        if markers is not None and bottom_top is not None:
            mk = np.asarray(markers, dtype=np.float64)
            b = mk[:, list(bottom_top[0]), :]
            t = mk[:, list(bottom_top[1]), :]
            pred_top = np.einsum("nij,nkj->nki", Rt, b) + Tt[:, None, :]
            out["fit_mm"] = 1e3 * np.linalg.norm(pred_top - t, axis=-1)
        return out
    if target_type == "bezier":
        if markers is None or uv is None:
            raise ConfigError("Bezier errors need the captured markers and their (u, v) parameters")
        mk = np.asarray(markers, dtype=np.float64)
        uv = np.asarray(uv, dtype=np.float64)
        if mk.ndim != 3 or mk.shape[0] != y_true.shape[0] or mk.shape[1] != uv.shape[0]:
            raise LayoutMismatchError(f"markers {mk.shape} do not match targets {y_true.shape} and uv {uv.shape}")
        cp, ct = _ctrl(y_pred, grid), _ctrl(y_true, grid)
        out["surface_mm"] = surface_error_mm(cp, uv, mk)
        # learning error alone: predicted vs fitted surface at the markers' (u, v)
        out["pred_vs_fit_mm"] = surface_error_mm(cp, uv, bezier_evaluate(ct, uv))
        out["pred_vs_fit_mm"][~np.isfinite(mk).all(axis=-1)] = np.nan
        out["fit_mm"] = surface_error_mm(ct, uv, mk)
        return out
    if target_type == "markers":
        if y_true.ndim != 2 or y_true.shape[1] % 3:
            raise LayoutMismatchError(f"marker targets must be (N, 3 K); got {y_true.shape}")
        d = (y_pred - y_true).reshape(y_true.shape[0], -1, 3)
        out["marker_mm"] = 1e3 * np.linalg.norm(d, axis=-1)
        return out
    raise ConfigError(f"unknown target type {target_type!r} (expected 'rigid', 'bezier' or 'markers')")


def _summary_dict(s: ErrorSummary) -> dict[str, float]:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in s._asdict().items()}


class EvaluationResult(NamedTuple):
    """A model's errors on one split of a dataset.

    Attributes
    ----------
    model_type : ``lstm``, ``fnn``, ``svr``, ``svr-nystroem``, ``mvlr`` (or a free label)
    robot : ``joint`` or ``membrane``
    target_type : ``rigid`` or ``bezier``
    grid : (m + 1, n + 1) Bezier control grid, (0, 0) for rigid
    split : the dataset split evaluated (``test``, ``val``, ``train``)
    channels : sensor channels the model used, in order
    errors : metric -> per-frame float64 errors (units in the key): rigid ``yaw_deg``,
        ``pitch_deg``, ``roll_deg``, ``geodesic_deg``, ``translation_mm`` (N,) and ``fit_mm``
        (N, 3); bezier ``surface_mm``, ``pred_vs_fit_mm`` and ``fit_mm`` (N, M)
    summary : metric -> ErrorSummary over all finite values of ``errors[metric]``
    y_pred : (N, D) float64 predicted targets, SI, robot frame
    y_true : (N, D) float64 captured targets
    t : (N,) float64 marker frame times, seconds
    episode : (N,) str, the episode of each frame
    uv : (M, 2) float64 marker parameters (bezier) or None
    marker_names : names of the M markers of ``markers``/``uv``
    target_names : D target names
    info : JSON-serialisable provenance (model, dataset, config, seed, version)
    markers : (N, M, 3) float64, metres, robot frame, the captured markers (NaN = missing), or None
    """

    model_type: str
    robot: str
    target_type: str
    grid: tuple[int, int]
    split: str
    channels: tuple[str, ...]
    errors: dict[str, np.ndarray]
    summary: dict[str, ErrorSummary]
    y_pred: np.ndarray
    y_true: np.ndarray
    t: np.ndarray
    episode: np.ndarray
    uv: np.ndarray | None
    marker_names: tuple[str, ...]
    target_names: tuple[str, ...]
    info: dict[str, Any]
    markers: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.y_true.shape[0])

    @property
    def label(self) -> str:
        """Short name for tables and plots: ``model_type`` plus the grid for Bezier targets."""
        if self.target_type == "bezier":
            return f"{self.model_type} {self.grid[0]}x{self.grid[1]}"
        return self.model_type

    def to_dict(self, arrays: bool = True) -> dict[str, Any]:
        """JSON-serialisable dict (summaries always; per-frame arrays when ``arrays``)."""
        d: dict[str, Any] = {
            "format": RESULT_FORMAT,
            "format_version": 1,
            "model_type": self.model_type,
            "robot": self.robot,
            "target_type": self.target_type,
            "grid": list(self.grid),
            "split": self.split,
            "n_frames": self.n_frames,
            "channels": list(self.channels),
            "summary": {k: _summary_dict(v) for k, v in self.summary.items()},
            "marker_names": list(self.marker_names),
            "target_names": list(self.target_names),
            "info": self.info,
        }
        if arrays:
            d["arrays"] = {
                "errors": {k: v for k, v in self.errors.items()},
                "y_pred": self.y_pred,
                "y_true": self.y_true,
                "t": self.t,
                "episode": [str(e) for e in self.episode],
                "uv": self.uv,
                "markers": self.markers,
            }
        return _jsonable(json.loads(to_json(d)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str | None = None) -> "EvaluationResult":
        """Inverse of :meth:`to_dict` (with arrays)."""
        if d.get("format") != RESULT_FORMAT:
            raise FormatError(source, f"not a softsense evaluation result (format {d.get('format')!r})",
                              expected=RESULT_FORMAT)
        if "arrays" not in d:
            raise FormatError(source, "evaluation result has no per-frame arrays (written with arrays=False)")
        a = d["arrays"]
        errors = {k: _nan_array(v) for k, v in a["errors"].items()}
        summary = {k: summarize_errors(v) for k, v in errors.items()}
        uv = None if a.get("uv") is None else _nan_array(a["uv"])
        y_pred, y_true = _nan_array(a["y_pred"]), _nan_array(a["y_true"])
        if y_pred.ndim != 2 or y_pred.shape != y_true.shape:
            raise FormatError(source, f"predictions {y_pred.shape} and targets {y_true.shape} are not (N, D)")
        return cls(d["model_type"], d["robot"], d["target_type"], tuple(d["grid"]), d["split"],
                   tuple(d["channels"]), errors, summary, y_pred, y_true,
                   _nan_array(a["t"]), np.array(a["episode"], dtype=str), uv,
                   tuple(d["marker_names"]), tuple(d["target_names"]), dict(d.get("info") or {}),
                   None if a.get("markers") is None else _nan_array(a["markers"]))


def _jsonable(obj: Any) -> Any:
    """Replace non-finite floats (JSON has no NaN) by None, recursively."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    return obj


def _nan_array(x) -> np.ndarray:
    """Nested lists with None (JSON null), or an array -> float64 array with NaN."""
    if isinstance(x, np.ndarray):
        return x.astype(np.float64)

    def conv(v):
        if isinstance(v, list):
            return [conv(w) for w in v]
        return np.nan if v is None else v
    return np.asarray(conv(x), dtype=np.float64)


def _summaries(errors: Mapping[str, np.ndarray]) -> dict[str, ErrorSummary]:
    return {k: summarize_errors(v) for k, v in errors.items()}


def evaluate_arrays(y_pred: np.ndarray, y_true: np.ndarray, *, target_type: str, robot: str,
                    grid: Sequence[int] = (0, 0), markers: np.ndarray | None = None,
                    uv: np.ndarray | None = None, marker_names: Sequence[str] = (),
                    target_names: Sequence[str] = (), t: np.ndarray | None = None,
                    episode: np.ndarray | None = None, model_type: str = "model", split: str = "test",
                    channels: Sequence[str] = (), info: Mapping[str, Any] | None = None) -> EvaluationResult:
    """An :class:`EvaluationResult` from predictions and captured targets.

    ``y_pred``, ``y_true`` : (N, D) float64 SI robot frame; ``markers`` (N, M, 3) metres robot
    frame; ``uv`` (M, 2); ``t`` (N,) seconds; ``episode`` (N,) str. For rigid targets the
    fitting residual uses the markers named ``*B1..B3`` / ``*T1..T3`` (or the first / last three).
    """
    y_pred = np.asarray(y_pred, dtype=np.float64)
    y_true = np.asarray(y_true, dtype=np.float64)
    N = y_true.shape[0]
    bt = None
    if target_type == "rigid" and markers is not None and np.asarray(markers).shape[1:] == (6, 3):
        bt = _bottom_top(marker_names)
    errors = shape_errors(target_type, y_pred, y_true, grid=grid, markers=markers, uv=uv, bottom_top=bt)
    g = (0, 0) if target_type == "rigid" else tuple(int(x) for x in grid)
    return EvaluationResult(
        model_type=str(model_type), robot=str(robot), target_type=target_type, grid=g, split=split,
        channels=tuple(channels), errors=errors, summary=_summaries(errors), y_pred=y_pred, y_true=y_true,
        t=np.zeros(N) if t is None else np.asarray(t, dtype=np.float64),
        episode=np.full(N, "", dtype=object).astype(str) if episode is None else np.asarray(episode).astype(str),
        uv=None if uv is None else np.asarray(uv, dtype=np.float64),
        marker_names=tuple(marker_names), target_names=tuple(target_names), info=dict(info or {}),
        markers=None if markers is None else np.asarray(markers, dtype=np.float64))


def _bottom_top(names: Sequence[str]) -> tuple[list[int], list[int]]:
    short = [n.split(":", 1)[-1] for n in names]
    try:
        return [short.index(f"B{i}") for i in (1, 2, 3)], [short.index(f"T{i}") for i in (1, 2, 3)]
    except ValueError:
        return [0, 1, 2], [3, 4, 5]


def evaluate_model(model: Any, dataset: Any, split: str = "test", *, channels: Sequence[str] | None = None,
                   max_frames: int | None = None, backend: str | None = None) -> EvaluationResult:
    """Predict one split of a dataset with a model and compute the paper's metrics.

    Parameters
    ----------
    model : a model directory (path) or a fitted estimator (as returned by
        :func:`softsense.learn.load_model`); its layout (channels, window, targets) is checked
        against the dataset first (:class:`LayoutMismatchError` when they differ)
    dataset : an HDF5 dataset path or a ``Dataset`` (:func:`softsense.capture.dataset.read_dataset`)
    split : ``"test"`` (default), ``"val"`` or ``"train"``
    channels : use these dataset channels as the model's inputs (a channel-subset model). By
        default all dataset channels in their stored order, which must equal the model's
        list; a model trained on a proper subset of the dataset's channels gets its columns
        by name. The same channels in another order are refused (another wiring or layout).
    max_frames : evaluate at most this many frames (evenly spaced), for quick studies
    backend : None (default): the estimator's own ``predict`` (torch eager for lstm/fnn);
        ``"numpy"``, ``"onnx"`` or ``"auto"``: the runtime's inference path of a model
        *directory* (:func:`softsense.modelfile.make_backend`: what ``softsense live`` predicts
        with; ONNX Runtime on one thread, numpy when onnxruntime is absent for "auto")

    The model's robot and sensor layout id are checked against the dataset's (when both are
    known), besides channels, window, rate and targets.

    Returns
    -------
    EvaluationResult
    """
    from softsense.learn import data as _data

    ds = _data.as_dataset(dataset)
    est, minfo = _data.as_model(model)
    arr = _data.split_arrays(ds, split)
    if arr.x.shape[0] == 0:
        raise ConfigError(f"the dataset has no frames in split {split!r}")
    mchan = tuple(minfo.get("channels") or ())
    dchan = tuple(ds.info.channels)
    if channels is not None:
        use = tuple(channels)
    elif mchan and set(mchan) < set(dchan):
        use = mchan  # a channel-subset model (sensor studies): its columns, by name
    else:
        use = dchan  # all channels as stored: the model must have exactly this list, same order
    x = _data.select_channels(arr.x, dchan, use)
    _data.check_model_dataset(est, minfo, ds.info, use)
    if minfo.get("input_calibration") and (ds.info.provenance or {}).get(_data.REST_CALIBRATION_KEY):
        raise LayoutMismatchError(
            f"{ds.path}: the dataset's counts are already rest-calibrated (provenance.rest_calibration) and the "
            "model calibrates its raw inputs itself (input_calibration): the counts would be calibrated twice; "
            "build the dataset with `softsense dataset --rest-calibrate off`")
    if all(k in minfo for k in ("channels", "window", "sensor_rate", "robot")):
        from softsense.modelfile import check_compatible

        check_compatible(minfo, robot=ds.info.robot,
                         layout_id=(ds.info.provenance or {}).get("layout_ids") or None)
    predict = est.predict
    used_backend = "estimator"
    if backend is not None:
        if not isinstance(model, (str, Path)):
            raise ConfigError(f"backend {backend!r} needs a model directory, not a fitted estimator")
        from softsense.modelfile import make_backend, read_model

        be = make_backend(read_model(model), backend)
        predict, used_backend = be.fn, be.name
        log.info("evaluate: backend %s", be.note)
    idx = np.arange(x.shape[0])
    if max_frames is not None and x.shape[0] > max_frames:
        idx = np.unique(np.linspace(0, x.shape[0] - 1, max_frames).round().astype(int))
    y_pred = np.asarray(predict(x[idx]), dtype=np.float64)
    info = {
        "model": minfo.get("path"),
        "dataset": getattr(ds, "path", None),
        "split": split,
        "backend": used_backend,
        "provenance": provenance(tool="softsense evaluate", config={"split": split, "channels": list(use),
                                                                    "max_frames": max_frames}),
        "model_training": minfo.get("training"),
    }
    return evaluate_arrays(
        y_pred, arr.y[idx], target_type=ds.info.target_type, robot=ds.info.robot, grid=ds.info.grid,
        markers=arr.markers[idx], uv=_data.dataset_uv(ds), marker_names=tuple(ds.info.marker_names),
        target_names=tuple(ds.info.target_names), t=arr.t[idx], episode=arr.episode[idx],
        model_type=minfo.get("model_type", type(est).__name__), split=split, channels=use, info=info)


def save_result(result: EvaluationResult, path: str | Path, *, arrays: bool = True) -> Path:
    """Write a result: ``path`` (JSON: summaries, layout, provenance) and, with ``arrays``, the
    per-frame arrays beside it in ``<stem>.npz`` (numpy, no pickles; the JSON names it).

    Both are written atomically, the NPZ first, so a JSON never points to a missing file.
    Returns the JSON path.
    """
    path = Path(path)
    d = result.to_dict(arrays=False)
    if arrays:
        npz = path.with_suffix(".npz")
        blobs = {f"errors__{k}": np.asarray(v, dtype=np.float64) for k, v in result.errors.items()}
        blobs.update(y_pred=result.y_pred, y_true=result.y_true, t=result.t,
                     episode=np.asarray(result.episode).astype(str))
        if result.uv is not None:
            blobs["uv"] = np.asarray(result.uv, dtype=np.float64)
        if result.markers is not None:
            blobs["markers"] = np.asarray(result.markers, dtype=np.float64)
        with atomic_path(npz, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **blobs)
        d["arrays_file"] = npz.name
    with atomic_open(path, "w") as fh:
        json.dump(d, fh, indent=1)
    return path


def load_result(path: str | Path) -> EvaluationResult:
    """Read a result written by :func:`save_result` (``FormatError`` if it is not one)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(path, f"cannot read evaluation result: {exc}") from exc
    if not isinstance(d, dict):
        raise FormatError(path, "not a softsense evaluation result")
    if "arrays" not in d and d.get("arrays_file"):
        npz = path.parent / str(d["arrays_file"])
        try:
            with np.load(npz, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise FormatError(npz, f"cannot read the result's arrays: {exc}") from exc
        d = dict(d)
        d["arrays"] = {"errors": {k[len("errors__"):]: v for k, v in a.items() if k.startswith("errors__")},
                       "y_pred": a.get("y_pred"), "y_true": a.get("y_true"), "t": a.get("t"),
                       "episode": a.get("episode", np.zeros(0, str)).tolist(), "uv": a.get("uv"),
                       "markers": a.get("markers")}
    return EvaluationResult.from_dict(d, source=str(path))
