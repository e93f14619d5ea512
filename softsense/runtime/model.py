"""Load an exported model directory for live prediction, without importing training code.

A model directory (docs/architecture.md, "Model directory") holds ``model.json`` and either
``model.ts`` (TorchScript; torch models) or ``weights.npz`` (sklearn-type models).

* ``model.ts``: loaded with ``torch.jit.load``; input ``(B, W, C)`` float32 raw counts, output
  ``(B, D)`` float32 raw targets (normalisation baked in). torch is imported only here, on use.
* ``weights.npz`` with ``model_type = "mvlr"`` (the documented minimum, read here):
  ``coef (D, W*C)`` and ``intercept (D,)`` float64, applied to the window flattened
  row-major (oldest sample first, channels fastest): ``y = coef @ x.ravel() + intercept``.
  Optional arrays ``x_mean, x_std (C,)`` (then ``x`` is normalised per channel first) and
  ``y_mean, y_std (D,)`` (then the output is de-normalised: ``y * y_std + y_mean``).
* other ``weights.npz`` models (svr, svr-nystroem, ...): delegated to
  ``softsense.learn.npz_predict`` (a numpy-only predictor) when that module exists; it must
  provide ``load_npz_predictor(model_dir, spec_dict) -> callable((B, W, C) float32) -> (B, D)``.
  After importing it we check no training module was pulled in.
"""

from __future__ import annotations

import importlib
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from softsense.errors import FormatError, LayoutMismatchError

__all__ = ["ModelSpec", "LiveModel", "load_model", "check_layout"]

log = logging.getLogger(__name__)

_FORBIDDEN = ("softsense.learn.models", "softsense.learn.training")


@dataclass(frozen=True)
class ModelSpec:
    """What ``model.json`` says about a model (the fields the runtime uses).

    channels : C channel names, the order the model expects
    window : W samples per prediction (oldest first)
    sensor_rate : Hz of the sensor stream the model was trained on
    target_type : "rigid" (D = 12: R row-major, T metres) or "bezier" (D = 3 (m+1)(n+1))
    grid : (m+1, n+1) control-grid shape for "bezier"; (0, 0) for "rigid"
    """

    model_type: str
    robot: str
    target_type: str
    grid: tuple[int, int]
    channels: tuple[str, ...]
    channel_units: tuple[str, ...]
    window: int
    sensor_rate: float
    marker_rate: float
    target_names: tuple[str, ...]
    input_norm: dict[str, Any] | None
    output_norm: dict[str, Any] | None
    raw: dict[str, Any]

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def n_outputs(self) -> int:
        if self.target_type == "rigid":
            return 12
        return 3 * self.grid[0] * self.grid[1]


class LiveModel:
    """A loaded model: ``spec`` and ``predict(windows) -> (B, D) float64 raw targets``."""

    def __init__(self, spec: ModelSpec, fn: Callable[[np.ndarray], np.ndarray], path: Path, backend: str):
        self.spec = spec
        self.path = path
        self.backend = backend  # "torchscript" | "mvlr" | "npz_predict"
        self._fn = fn

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """Predict raw targets.

        windows : (B, W, C) raw counts (any real dtype; cast to float32), oldest sample first
        returns : (B, D) float64 raw targets (SI units, robot frame)
        """
        x = np.ascontiguousarray(windows, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != (self.spec.window, self.spec.n_channels):
            raise ValueError(f"windows must be (B, {self.spec.window}, {self.spec.n_channels}), got {x.shape}")
        y = np.asarray(self._fn(x), dtype=np.float64)
        return y.reshape(x.shape[0], -1)


def _spec_from_json(path: Path) -> ModelSpec:
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise FormatError(path, "model.json not found: not a model directory") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"not valid JSON: {exc}") from None
    if not isinstance(d, dict) or d.get("format") != "softsense-model":
        raise FormatError(path, "not a softsense model", expected='format = "softsense-model"')
    if d.get("format_version") != 1:
        raise FormatError(path, f"unsupported format_version {d.get('format_version')!r}", expected="1")
    try:
        channels = tuple(str(c) for c in d["channels"])
        target_type = str(d["target_type"])
        grid = tuple(int(g) for g in d.get("grid", (0, 0)))
        spec = ModelSpec(
            model_type=str(d["model_type"]),
            robot=str(d.get("robot", "")),
            target_type=target_type,
            grid=(grid[0], grid[1]),
            channels=channels,
            channel_units=tuple(str(u) for u in d.get("channel_units", ["counts"] * len(channels))),
            window=int(d["window"]),
            sensor_rate=float(d.get("sensor_rate", 1000.0)),
            marker_rate=float(d.get("marker_rate", 100.0)),
            target_names=tuple(str(t) for t in d.get("target_names", ())),
            input_norm=d.get("input_norm"),
            output_norm=d.get("output_norm"),
            raw=d,
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise FormatError(path, f"missing or malformed field: {exc}") from None
    if target_type not in ("rigid", "bezier"):
        raise FormatError(path, f"unknown target_type {target_type!r}", expected='"rigid" or "bezier"')
    if target_type == "bezier" and min(spec.grid) < 2:
        raise FormatError(path, f"bezier grid {spec.grid} too small", expected="at least 2 x 2")
    if spec.window < 1 or not channels:
        raise FormatError(path, "window and channels must be non-empty")
    return spec


def _load_torchscript(path: Path, spec: ModelSpec) -> Callable[[np.ndarray], np.ndarray]:
    import torch  # optional heavy dependency: imported on use

    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # torch raises RuntimeError/ValueError variants
        raise FormatError(path, f"cannot load TorchScript: {exc}") from None
    module.eval()

    def fn(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return module(torch.from_numpy(x)).numpy()

    return fn


def _load_mvlr(path: Path, spec: ModelSpec) -> Callable[[np.ndarray], np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
    except (OSError, ValueError) as exc:
        raise FormatError(path, f"cannot read npz: {exc}") from None
    for k in ("coef", "intercept"):
        if k not in arrays:
            raise FormatError(path, f"array {k!r} missing", expected="coef (D, W*C), intercept (D,)")
    coef, icpt = arrays["coef"], arrays["intercept"]
    w, c, d = spec.window, spec.n_channels, spec.n_outputs
    if coef.shape != (d, w * c) or icpt.shape != (d,):
        raise FormatError(path, f"coef {coef.shape} / intercept {icpt.shape}",
                          expected=f"coef ({d}, {w * c}), intercept ({d},)")
    xm = arrays.get("x_mean")
    xs = arrays.get("x_std")
    ym = arrays.get("y_mean")
    ys = arrays.get("y_std")
    coef_t = np.ascontiguousarray(coef.T)

    def fn(x: np.ndarray) -> np.ndarray:
        x = x.astype(np.float64)
        if xm is not None and xs is not None:
            x = (x - xm) / xs
        y = x.reshape(x.shape[0], -1) @ coef_t + icpt
        if ym is not None and ys is not None:
            y = y * ys + ym
        return y

    return fn


def _load_npz_predict(model_dir: Path, spec: ModelSpec) -> Callable[[np.ndarray], np.ndarray]:
    try:
        mod = importlib.import_module("softsense.learn.npz_predict")
    except ImportError:
        raise FormatError(model_dir / "weights.npz",
                          f"model_type {spec.model_type!r} needs softsense.learn.npz_predict, which is not installed",
                          expected="model_type 'mvlr' or a TorchScript model.ts") from None
    bad = [m for m in _FORBIDDEN if m in sys.modules]
    if bad:
        log.warning("softsense.learn.npz_predict imported training modules %s", bad)
    return mod.load_npz_predictor(model_dir, spec.raw)


def load_model(model_dir: str | Path) -> LiveModel:
    """Load a model directory (``model.json`` + ``model.ts`` or ``weights.npz``).

    Raises :class:`softsense.errors.FormatError` for a missing or malformed directory.
    """
    model_dir = Path(model_dir)
    spec = _spec_from_json(model_dir / "model.json")
    ts = model_dir / "model.ts"
    npz = model_dir / "weights.npz"
    if ts.is_file():
        fn, backend = _load_torchscript(ts, spec), "torchscript"
    elif npz.is_file() and spec.model_type == "mvlr":
        fn, backend = _load_mvlr(npz, spec), "mvlr"
    elif npz.is_file():
        fn, backend = _load_npz_predict(model_dir, spec), "npz_predict"
    else:
        raise FormatError(model_dir, "no model.ts or weights.npz in model directory")
    return LiveModel(spec, fn, model_dir, backend)


def check_layout(spec: ModelSpec, n_channels: int, channels: Sequence[str] | None = None) -> None:
    """Raise :class:`LayoutMismatchError` if a stream's channels differ from the model's.

    n_channels : channel count of the stream (from its frames)
    channels : channel names in stream order, if the stream announces them (CSV mode)
    """
    if n_channels != spec.n_channels:
        raise LayoutMismatchError(
            f"the sensor stream has {n_channels} channels but the model expects {spec.n_channels} "
            f"({', '.join(spec.channels)})")
    if channels is not None and tuple(channels) != spec.channels:
        raise LayoutMismatchError(
            f"the sensor stream's channels are {list(channels)} but the model expects {list(spec.channels)} "
            "(same names in this order)")
