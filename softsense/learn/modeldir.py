"""The model directory: save, load, layout checks and export (docs/architecture.md, "Model directory").

A model directory is self-describing, so the live runtime can use it without ``softsense.learn``::

    model.json           everything needed to feed the model and read its output (below)
    weights.safetensors  torch models: the net's state dict (float32; normalisation buffers
                         included; see softsense.learn.npz_predict for the math)
    model.ts             torch models: TorchScript, input (B, W, C) float32 raw counts ->
                         output (B, D) float32 raw SI targets, normalisation baked in
    model.onnx           torch models, only when the ``onnx`` package is installed (same I/O)
    weights.npz          svr / svr-nystroem / mvlr: documented arrays (softsense.learn.npz_predict),
                         np.load(path, allow_pickle=False)

``model.json`` fields: ``format`` ("softsense-model"), ``format_version`` (1),
``softsense_version``, ``model_type``, ``robot``, ``layout_id``, ``target_type``, ``grid``,
``target_names`` (D), ``channels`` (C, in input order), ``channel_units``, ``window`` (W),
``sensor_rate`` and ``marker_rate`` (Hz), ``input_norm`` {mean, std} (C each, counts),
``output_norm`` {mean, std} (D each, target units), ``input`` (shape, dtype, units, order),
``output`` (shape, dtype, units), ``architecture`` (hidden units, activation, ``tanh_outputs``
indices), ``hyperparameters``, ``training`` (seed, epochs, ...), ``metrics``, ``files``
(name -> sha256), ``provenance``.

The directory is written into a temporary sibling folder and renamed into place, so a failed
save leaves no partial model; :func:`load_model` verifies the sha256 of the weight files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softsense import __version__
from softsense.errors import ConfigError, FormatError, LayoutMismatchError
from softsense.learn.models import Estimator, model_class
from softsense.learn.spec import spec_from_info
from softsense.provenance import provenance, to_json

__all__ = [
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "save_model",
    "load_model",
    "read_model_info",
    "check_compatible",
    "describe_layout",
    "export_torchscript",
    "load_weight_arrays",
]

log = logging.getLogger(__name__)

MODEL_FORMAT = "softsense-model"
MODEL_FORMAT_VERSION = 1
_OWN_FILES = ("model.json", "weights.safetensors", "weights.npz", "model.ts", "model.onnx")
_REQUIRED_INFO = ("robot", "channels", "sensor_rate", "marker_rate")
# fields provenance() sets itself (an old record passed back in, e.g. on re-save, must not clash)
_PROVENANCE_OWN = ("softsense_version", "tool", "seed", "config", "created_utc", "python")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _is_torch(est: Estimator) -> bool:
    return est.model_type in ("lstm", "fnn")


def _probe_windows(est: Estimator, n: int = 16) -> np.ndarray:
    """(n, W, C) float32 raw windows around the training distribution (fixed seed)."""
    rng = np.random.default_rng(12345)
    z = rng.standard_normal((n, est.window_, est.n_channels_))
    return (est.input_mean_ + z * est.input_std_).astype(np.float32)


def export_torchscript(est: Estimator, path: str | Path, *, check: bool = True) -> Path:
    """Write the TorchScript export of a fitted lstm/fnn model to ``path`` (atomically).

    The scripted module maps (B, W, C) float32 raw counts to (B, D) float32 raw targets. With
    ``check`` the reloaded script is run on probe windows and must reproduce the eager model
    (max abs difference <= 1e-6 relative to the output scale), else RuntimeError.
    """
    import torch

    from softsense._io import atomic_path

    if not _is_torch(est):
        raise ConfigError(f"TorchScript export exists for lstm/fnn models, not {est.model_type}")
    est._check_fitted()
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated.*")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        scripted = torch.jit.script(est.net_.eval())
        with atomic_path(path) as tmp:
            torch.jit.save(scripted, str(tmp))
        if check:
            loaded = torch.jit.load(str(path))
            x = torch.from_numpy(_probe_windows(est))
            with torch.inference_mode():
                a = est.net_(x)
                b = loaded(x)
            scale = float(a.abs().max()) + 1e-12
            err = float((a - b).abs().max())
            if not err <= 1e-6 * max(scale, 1.0):
                raise RuntimeError(f"TorchScript export differs from the eager model by {err:g}")
    return path


def _export_onnx(est: Estimator, path: Path) -> bool:
    """Write model.onnx when the ``onnx`` package is available; True on success."""
    try:
        import onnx  # noqa: F401
    except ImportError:
        return False
    import torch

    try:
        x = torch.from_numpy(_probe_windows(est, 1))
        torch.onnx.export(est.net_.eval(), (x,), str(path), input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}})
        return True
    except Exception as exc:  # noqa: BLE001 - ONNX is optional; never fail a save over it
        log.warning("ONNX export failed (%s); model.onnx not written", exc)
        with_path = Path(path)
        if with_path.exists():
            with_path.unlink()
        return False


def _build_info(est: Estimator, info: Mapping[str, Any]) -> dict[str, Any]:
    missing = [k for k in _REQUIRED_INFO if k not in info]
    if missing:
        raise ConfigError(f"save_model needs info fields {', '.join(missing)}")
    spec = est.spec_
    channels = [str(c) for c in info["channels"]]
    if len(channels) != est.n_channels_:
        raise LayoutMismatchError(f"the model was trained on {est.n_channels_} channels; "
                                  f"info names {len(channels)}: {channels}")
    units = [str(u) for u in info.get("channel_units", ["counts"] * len(channels))]
    if len(units) != len(channels):
        raise ConfigError(f"{len(units)} channel_units for {len(channels)} channels")
    if "window" in info and int(info["window"]) != est.window_:
        raise LayoutMismatchError(f"the model was trained on windows of {est.window_}; info says {info['window']}")
    for key, want in (("target_type", spec.target_type), ("grid", list(spec.grid)),
                      ("target_names", list(spec.names))):
        if key in info and info[key] is not None:
            got = list(info[key]) if key != "target_type" else info[key]
            if key == "grid":
                got = [int(v) for v in got]
            if key == "target_names":
                got = [str(v) for v in got]
            if got != want:
                raise LayoutMismatchError(f"the model was trained for {key} {want}; info says {got}")
    is_torch = _is_torch(est)
    D = spec.dim
    W, C = est.window_, est.n_channels_
    arch: dict[str, Any] = {"tanh_outputs": [i for i, m in enumerate(spec.rotation_mask()) if m] if is_torch else []}
    if is_torch:
        arch.update({"hidden": int(est.hidden), "activation": est.activation, "layers": 1,
                     "head": "linear, tanh on tanh_outputs"})
    elif est.model_type == "mvlr":
        arch.update({"kind": "ordinary least squares on the flattened standardised window"})
    else:
        arch.update({"kind": "RBF kernel on the flattened standardised window",
                     "gamma": float(np.asarray(est.arrays_["gamma"]).item())})
    training = dict(est.training_info_)
    training.update(dict(info.get("training", {}) or {}))
    training.setdefault("seed", getattr(est, "seed", None))
    return {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "softsense_version": __version__,
        "model_type": est.model_type,
        "robot": str(info["robot"]),
        "layout_id": info.get("layout_id"),
        "target_type": spec.target_type,
        "grid": list(spec.grid),
        "target_names": list(spec.names),
        "channels": channels,
        "channel_units": units,
        "window": W,
        "sensor_rate": float(info["sensor_rate"]),
        "marker_rate": float(info["marker_rate"]),
        "input_norm": {"mean": est.input_mean_.tolist(), "std": est.input_std_.tolist()},
        "output_norm": {"mean": est.output_mean_.tolist(), "std": est.output_std_.tolist()},
        "input": {"shape": ["B", W, C], "dtype": "float32", "units": "raw sensor values in channel_units",
                  "order": "oldest sample first; axis 2 in the order of channels",
                  "flatten": "row-major, feature index w * C + c (fnn, svr, svr-nystroem, mvlr)"},
        "output": {"shape": ["B", D], "dtype": "float32 (model.ts) / float64 (numpy)",
                   "units": "SI target units (metres; rotation entries dimensionless)",
                   "order": "target_names"},
        "architecture": arch,
        "hyperparameters": est.get_params(),
        "training": training,
        "metrics": dict(info.get("metrics", {}) or {}),
        "provenance": provenance(tool=str(info.get("tool", "softsense.learn.save_model")),
                                 config=info.get("config"), seed=getattr(est, "seed", None),
                                 **{k: v for k, v in dict(info.get("provenance", {}) or {}).items()
                                    if k not in _PROVENANCE_OWN}),
    }


def save_model(est: Estimator, directory: str | Path, *, info: Mapping[str, Any]) -> Path:
    """Write a fitted estimator as a model directory (replacing an existing model directory).

    Parameters
    ----------
    est : a fitted estimator of any model type
    directory : the model directory to write (created; an existing *model* directory is replaced;
        a non-empty folder that holds anything else is refused)
    info : layout and bookkeeping fields: ``robot``, ``channels`` (C names, input order),
        ``sensor_rate``, ``marker_rate`` (Hz) required; ``channel_units`` (default "counts"),
        ``layout_id``, ``window``/``target_type``/``grid``/``target_names`` (checked against the
        model when given), ``training`` (merged into the model's training info), ``metrics``,
        ``config``, ``tool`` and ``provenance`` (extra provenance fields) optional. The HDF5
        dataset's root attributes (decoded from JSON) fit here directly.

    Returns the directory path.
    """
    est._check_fitted()
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory} exists and is not a directory")
    if directory.is_dir():
        foreign = [p.name for p in directory.iterdir() if p.name not in _OWN_FILES]
        if foreign:
            raise ConfigError(f"{directory} holds files that are not part of a model directory "
                              f"({', '.join(sorted(foreign)[:5])}): refusing to replace it")
    meta = _build_info(est, info)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".part", dir=directory.parent))
    try:
        files: dict[str, str] = {}
        if _is_torch(est):
            from safetensors.torch import save_file

            state = {k: v.detach().contiguous() for k, v in est.net_.state_dict().items()}
            save_file(state, str(tmp / "weights.safetensors"),
                      metadata={"format": "softsense-weights", "model_type": est.model_type})
            files["weights"] = "weights.safetensors"
            export_torchscript(est, tmp / "model.ts")
            files["torchscript"] = "model.ts"
            if _export_onnx(est, tmp / "model.onnx"):
                files["onnx"] = "model.onnx"
        else:
            with open(tmp / "weights.npz", "wb") as fh:
                np.savez(fh, **est.arrays_)
            files["weights"] = "weights.npz"
        meta["files"] = {**files, "sha256": {name: _sha256(tmp / name) for name in files.values()}}
        with open(tmp / "model.json", "w", encoding="utf-8") as fh:
            fh.write(json.dumps(json.loads(to_json(meta)), indent=1, sort_keys=True))
            fh.write("\n")
        old = None
        if directory.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".old", dir=directory.parent))
            os.replace(directory, old / "m")
        os.replace(tmp, directory)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def read_model_info(directory: str | Path) -> dict[str, Any]:
    """The parsed model.json of a model directory (format checked)."""
    path = Path(directory) / "model.json"
    if not path.is_file():
        raise FormatError(path, "no model.json: not a softsense model directory")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"not valid JSON ({exc})") from None
    if not isinstance(info, dict) or info.get("format") != MODEL_FORMAT:
        raise FormatError(path, "not a softsense model description", expected=f'format "{MODEL_FORMAT}"')
    if int(info.get("format_version", -1)) > MODEL_FORMAT_VERSION:
        raise FormatError(path, f"format_version {info.get('format_version')} is newer than this softsense "
                                f"reads", expected=f"format_version <= {MODEL_FORMAT_VERSION}")
    for key in ("model_type", "target_type", "grid", "channels", "window", "input_norm", "output_norm",
                "target_names", "hyperparameters", "files"):
        if key not in info:
            raise FormatError(path, f"missing field {key!r}")
    return info


def load_weight_arrays(directory: str | Path, info: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
    """The weight arrays of a model directory as numpy (weights.npz, or weights.safetensors via
    ``safetensors.numpy``), sha256-checked against model.json."""
    directory = Path(directory)
    info = read_model_info(directory) if info is None else info
    name = info["files"]["weights"]
    path = directory / name
    if not path.is_file():
        raise FormatError(path, "weight file missing")
    want = info["files"].get("sha256", {}).get(name)
    if want is not None and _sha256(path) != want:
        raise FormatError(path, "weight file does not match model.json (sha256 differs)")
    if name.endswith(".npz"):
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    from safetensors.numpy import load_file
    return load_file(str(path))


def load_model(directory: str | Path) -> Estimator:
    """Load a model directory into a fitted estimator (predicting exactly as the saved one).

    The returned estimator carries ``model_info_`` (the model.json dict).
    """
    directory = Path(directory)
    info = read_model_info(directory)
    cls = model_class(info["model_type"])
    try:
        est = cls(**info["hyperparameters"])
    except TypeError as exc:
        raise FormatError(directory / "model.json", f"hyperparameters do not fit {cls.__name__} ({exc})") from None
    spec = spec_from_info(info)
    est.spec_ = spec
    est.window_ = int(info["window"])
    est.n_channels_ = len(info["channels"])
    est.input_mean_ = np.asarray(info["input_norm"]["mean"], np.float64)
    est.input_std_ = np.asarray(info["input_norm"]["std"], np.float64)
    est.output_mean_ = np.asarray(info["output_norm"]["mean"], np.float64)
    est.output_std_ = np.asarray(info["output_norm"]["std"], np.float64)
    est.training_info_ = dict(info.get("training", {}))
    if est.input_mean_.shape != (est.n_channels_,) or est.output_mean_.shape != (spec.dim,):
        raise FormatError(directory / "model.json", "normalisation sizes do not match channels/targets")
    arrays = load_weight_arrays(directory, info)
    if _is_torch(est):
        import torch

        est._restore_net({k: torch.from_numpy(np.array(v)) for k, v in arrays.items()})
    else:
        if str(np.asarray(arrays.get("model_type", "")).item()) != est.model_type:
            raise FormatError(directory / "weights.npz", f"weights are not a {est.model_type} model")
        est.arrays_ = arrays
    est.model_info_ = info
    return est


def _fmt_channels(channels: Sequence[str]) -> str:
    """'[LDR01..LDR12]' for a consecutive numbered run, else the explicit list."""
    ch = [str(c) for c in channels]
    if len(ch) >= 3:
        import re

        parts = [re.fullmatch(r"(.*?)(\d+)", c) for c in ch]
        if all(parts):
            prefixes = {p.group(1) for p in parts}
            nums = [int(p.group(2)) for p in parts]
            widths = {len(p.group(2)) for p in parts}
            if len(prefixes) == 1 and len(widths) == 1 and nums == list(range(nums[0], nums[0] + len(nums))):
                return f"[{ch[0]}..{ch[-1]}]"
    return "[" + ", ".join(ch) + "]"


def _fmt_rate(rate) -> str:
    r = float(rate)
    return f"{r:g} Hz"


def describe_layout(*, channels=None, window=None, sensor_rate=None, robot=None, target_type=None,
                    grid=None) -> str:
    """One-line description of a layout, e.g. 'channels [LDR01..LDR12] at 1000 Hz, window 10'."""
    parts = []
    if channels is not None:
        s = f"channels {_fmt_channels(channels)}"
        if sensor_rate is not None:
            s += f" at {_fmt_rate(sensor_rate)}"
        parts.append(s)
    elif sensor_rate is not None:
        parts.append(f"sensor rate {_fmt_rate(sensor_rate)}")
    if window is not None:
        parts.append(f"window {int(window)}")
    if robot is not None:
        parts.append(f"robot {robot!r}")
    if target_type is not None:
        t = str(target_type)
        if grid is not None and tuple(int(g) for g in grid) != (0, 0):
            t += f" {int(grid[0])}x{int(grid[1])}"
        parts.append(f"targets {t}")
    return ", ".join(parts)


def check_compatible(model_info: Mapping[str, Any] | Estimator | str | Path, *, channels: Sequence[str] | None,
                     window: int | None, sensor_rate: float | None, robot: str | None = None,
                     target_type: str | None = None, grid: Sequence[int] | None = None,
                     what: str = "data") -> None:
    """Refuse data or a stream whose layout differs from the model's, naming both layouts.

    Parameters
    ----------
    model_info : a model.json dict, a loaded estimator (its ``model_info_``) or a model directory
    channels : channel names of the data, in order (must equal the model's, same order)
    window : samples per window of the data
    sensor_rate : sensor sample rate of the data, Hz (equal within 1e-6 relative)
    robot, target_type, grid : compared when given (None: not checked)
    what : how to call the other side in the message ("data", "stream", ...)

    Raises
    ------
    LayoutMismatchError, e.g. "model expects channels [LDR01..LDR12] at 1000 Hz, window 10; data
    has channels [LDR01..LDR08] at 1000 Hz, window 10".
    """
    if isinstance(model_info, (str, Path)):
        model_info = read_model_info(model_info)
    elif isinstance(model_info, Estimator):
        if not hasattr(model_info, "model_info_"):
            raise ConfigError("this estimator was not loaded from a model directory: pass its model.json dict")
        model_info = model_info.model_info_
    m = model_info
    bad = []
    if channels is not None and [str(c) for c in channels] != [str(c) for c in m["channels"]]:
        bad.append("channels")
    if window is not None and int(window) != int(m["window"]):
        bad.append("window")
    if sensor_rate is not None and abs(float(sensor_rate) - float(m["sensor_rate"])) > 1e-6 * float(m["sensor_rate"]):
        bad.append("sensor_rate")
    if robot is not None and str(robot) != str(m.get("robot")):
        bad.append("robot")
    if target_type is not None and str(target_type) != str(m.get("target_type")):
        bad.append("target_type")
    if grid is not None and [int(g) for g in grid] != [int(g) for g in m.get("grid", (0, 0))]:
        bad.append("grid")
    if not bad:
        return
    show_targets = any(k in bad for k in ("target_type", "grid"))
    model_side = describe_layout(
        channels=m["channels"], window=m["window"], sensor_rate=m["sensor_rate"],
        robot=m.get("robot") if robot is not None else None,
        target_type=m.get("target_type") if (target_type is not None or show_targets) else None,
        grid=m.get("grid") if (target_type is not None or show_targets) else None)
    data_side = describe_layout(
        channels=channels, window=window, sensor_rate=sensor_rate, robot=robot,
        target_type=(target_type if target_type is not None else (m.get("target_type") if grid is not None else None)),
        grid=grid)
    raise LayoutMismatchError(f"model expects {model_side}; {what} has {data_side} (differs in {', '.join(bad)})")
