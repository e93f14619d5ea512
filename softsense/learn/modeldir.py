"""The model directory of a fitted estimator: save, load, layout checks, ONNX export.

The format itself (model.json fields, weight arrays, every check on reading) is defined and
read by :mod:`softsense.modelfile`, the one model-file module that ``softsense.runtime`` uses
too; this module turns estimators into that format and back::

    model.json           everything needed to feed the model and read its output
    weights.safetensors  torch models: the net's state dict (float32; normalisation buffers included)
    model.onnx           torch models, when the ``onnx`` package is installed: input (B, W, C)
                         float32 raw counts -> output (B, D) float32 raw SI targets
    weights.npz          svr / svr-nystroem / mvlr: documented arrays, np.load(allow_pickle=False)

TorchScript (``model.ts``, deprecated in torch 2.13) is no longer written; old directories that
hold one still load (their weights are read; model.ts is only hash-checked).

``model.json`` fields: ``format`` ("softsense-model"), ``format_version`` (1),
``softsense_version``, ``model_type``, ``robot``, ``layout_id``, ``target_type``, ``grid``,
``target_names`` (D), ``channels`` (C, in input order), ``channel_units``, ``window`` (W),
``sensor_rate`` and ``marker_rate`` (Hz), ``input_norm`` {mean, std} (C each, counts),
``output_norm`` {mean, std} (D each, target units), ``input`` (shape, dtype, units, order),
``output`` (shape, dtype, units), ``architecture`` (hidden units, activation, ``tanh_outputs``
indices), ``hyperparameters``, ``training`` (seed, epochs, ...), ``metrics``, ``files``
(name -> sha256), ``provenance``.

The directory is written into a temporary sibling folder, read back by the checked reader and
renamed into place, so a failed save leaves no partial model.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from softsense import __version__
from softsense.errors import ConfigError, FormatError, LayoutMismatchError
from softsense.learn.registry import model_class
from softsense.learn.spec import spec_from_info
from softsense.modelfile import format as _fmt
from softsense.modelfile.format import MODEL_FORMAT, MODEL_FORMAT_VERSION, describe_layout
from softsense.provenance import provenance, to_json

__all__ = [
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "save_model",
    "load_model",
    "read_model_info",
    "check_compatible",
    "describe_layout",
    "export_onnx",
    "export_torchscript",
    "load_weight_arrays",
]

log = logging.getLogger(__name__)

_REQUIRED_INFO = ("robot", "channels", "sensor_rate", "marker_rate")
# fields provenance() sets itself (an old record passed back in, e.g. on re-save, must not clash)
_PROVENANCE_OWN = ("softsense_version", "tool", "seed", "config", "created_utc", "python")


def _is_torch(est) -> bool:
    return est.model_type in ("lstm", "fnn")


def _probe_windows(est, n: int = 16) -> np.ndarray:
    """(n, W, C) float32 raw windows around the training distribution (fixed seed)."""
    rng = np.random.default_rng(12345)
    z = rng.standard_normal((n, est.window_, est.n_channels_))
    return (est.input_mean_ + z * est.input_std_).astype(np.float32)


def export_torchscript(est, path: str | Path, *, check: bool = True) -> Path:
    """Deprecated (torch.jit is deprecated in torch 2.13): write a TorchScript export of a fitted
    lstm/fnn model. Model directories no longer hold one; use :func:`export_onnx`.

    The scripted module maps (B, W, C) float32 raw counts to (B, D) float32 raw targets. With
    ``check`` the reloaded script must reproduce the eager model (<= 1e-6 relative), else RuntimeError.
    """
    import torch

    from softsense._io import atomic_path

    warnings.warn("export_torchscript is deprecated (torch.jit is); use export_onnx", DeprecationWarning,
                  stacklevel=2)
    if not _is_torch(est):
        raise ConfigError(f"TorchScript export exists for lstm/fnn models, not {est.model_type}")
    est._check_fitted()
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*torch.jit.*")
        scripted = torch.jit.script(est.net_.eval())
        with atomic_path(path) as tmp:
            torch.jit.save(scripted, str(tmp))
        if check:
            loaded = torch.jit.load(str(path))
            x = torch.from_numpy(_probe_windows(est))
            with torch.inference_mode():
                a, b = est.net_(x), loaded(x)
            err = float((a - b).abs().max())
            if not err <= 1e-6 * max(float(a.abs().max()), 1.0):
                raise RuntimeError(f"TorchScript export differs from the eager model by {err:g}")
    return path


#: ONNX export vs the eager torch model on probe windows, relative to max(1, output scale)
ONNX_EXPORT_TOL = 1e-5


def _torch_arrays(est) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in est.net_.state_dict().items()}


def _onnx_bytes(est, exporter: str) -> bytes:
    if exporter == "graph":
        from softsense.modelfile.onnx_backend import build_onnx

        return build_onnx(_torch_arrays(est), est.model_type)
    if exporter == "torch":
        import contextlib
        import io

        import torch

        x = torch.from_numpy(_probe_windows(est, 2))
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            for name in ("torch.onnx", "torch.export", "onnxscript"):
                logging.getLogger(name).setLevel(logging.ERROR)
            prog = torch.onnx.export(est.net_.eval(), (x,), None, input_names=["x"], output_names=["y"],
                                     dynamic_shapes=({0: torch.export.Dim("batch")},), dynamo=True,
                                     verbose=False, optimize=True)
        return prog.model_proto.SerializeToString()
    raise ConfigError(f"unknown ONNX exporter {exporter!r} (expected 'graph' or 'torch')")


def export_onnx(est, path: str | Path | None = None, *, exporter: str = "graph", check: bool = True) -> bytes:
    """The ONNX graph of a fitted lstm/fnn model: input ``x`` (B, W, C) float32 raw counts ->
    ``y`` (B, D) float32 raw SI targets (normalisation inside).

    exporter : ``"graph"`` (default; built from the weights by
        :func:`softsense.modelfile.onnx_backend.build_onnx`, needs ``onnx``, milliseconds) or
        ``"torch"`` (``torch.onnx.export(dynamo=True)``, needs ``onnx`` and ``onnxscript``, ~1-6 s)
    path : also write it there (atomically)
    check : run it with ONNX Runtime (when installed) on probe windows; it must match the eager
        model to :data:`ONNX_EXPORT_TOL` relative to max(1, output scale), else RuntimeError

    Returns the serialized model.
    """
    if not _is_torch(est):
        raise ConfigError(f"ONNX export exists for lstm/fnn models, not {est.model_type}")
    est._check_fitted()
    data = _onnx_bytes(est, exporter)
    if check:
        from softsense.modelfile.onnx_backend import OnnxPredictor, onnxruntime_available

        if onnxruntime_available():
            import torch

            x = _probe_windows(est)
            with torch.inference_mode():
                a = est.net_.eval()(torch.from_numpy(x)).numpy().astype(np.float64)
            b = OnnxPredictor(data, window=est.window_, n_channels=est.n_channels_, warmup=0)(x)
            err = float(np.abs(a - b).max())
            if not err <= ONNX_EXPORT_TOL * max(1.0, float(np.abs(a).max())):
                raise RuntimeError(f"ONNX export ({exporter}) differs from the eager model by {err:g}")
    if path is not None:
        from softsense._io import atomic_path

        with atomic_path(path) as tmp:
            Path(tmp).write_bytes(data)
    return data


def _onnx_writer(est, exporter: str | None):
    """model.onnx writer for write_model_dir (None: no ONNX; skipped when onnx is missing)."""
    from softsense.modelfile.onnx_backend import onnx_available

    if exporter is None or not _is_torch(est):
        return None
    if not onnx_available():
        log.info("the onnx package is not installed: model.onnx not written")
        return None

    def write(path: Path) -> bool:
        path.write_bytes(export_onnx(est, exporter=exporter))
        return True

    return write


def _build_info(est, info: Mapping[str, Any]) -> dict[str, Any]:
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
        "output": {"shape": ["B", D], "dtype": "float32 (model.onnx) / float64 (numpy)",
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


def save_model(est, directory: str | Path, *, info: Mapping[str, Any], onnx: str | None = "graph") -> Path:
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
        ``config``, ``tool`` and ``provenance`` (extra provenance fields) optional. A
        :class:`softsense.learn.calibration.CalibratedModel` is saved as its inner estimator
        plus its ``input_calibration`` record (the only way a record gets into a saved model,
        so a calibration always travels with the estimator it was applied to). The HDF5
        dataset's root attributes (decoded from JSON) fit here directly.
    onnx : exporter of model.onnx for lstm/fnn (``"graph"`` or ``"torch"``, see
        :func:`export_onnx`), or None for no model.onnx; skipped when ``onnx`` is not installed

    Returns the directory path.
    """
    from softsense.learn.calibration import CalibratedModel

    est._check_fitted()
    meta = _build_info(est, info)
    if isinstance(est, CalibratedModel):  # the record of the calibration the estimator predicts through
        meta["input_calibration"] = est.record()
    meta = json.loads(to_json(meta))
    arrays = _torch_arrays(est) if _is_torch(est) else dict(est.arrays_)
    writer = _onnx_writer(est, onnx)
    try:
        return _fmt.write_model_dir(directory, meta, arrays, extra={"onnx": writer} if writer else None)
    except FormatError as exc:  # what we wrote does not pass the reader: a bug or a non-finite model
        raise ConfigError(f"cannot save this model: {exc}") from None


def read_model_info(directory: str | Path) -> dict[str, Any]:
    """The checked model.json of a model directory (:func:`softsense.modelfile.read_info`)."""
    return _fmt.read_info(directory)


def load_weight_arrays(directory: str | Path, info: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
    """The checked weight arrays of a model directory (weights.npz, or weights.safetensors as
    numpy), sha256-checked against model.json (:func:`softsense.modelfile.read_weights`)."""
    directory = Path(directory)
    info = _fmt.read_info(directory) if info is None else _fmt.validate_info(dict(info), directory / "model.json")
    return _fmt.read_weights(directory, info)


def load_model(directory: str | Path):
    """Load a model directory into a fitted estimator (predicting exactly as the saved one).

    Every file is checked first (:func:`softsense.modelfile.read_model`: FormatError naming the
    file and what was expected). The returned estimator carries ``model_info_`` (the model.json dict).
    A directory with an ``input_calibration`` record loads as a
    :class:`softsense.learn.calibration.CalibratedModel` around the estimator (raw counts in).
    """
    directory = Path(directory)
    mf = _fmt.read_model(directory)
    info = mf.info
    path = directory / "model.json"
    cls = model_class(info["model_type"])
    hyper = info.get("hyperparameters")
    if not isinstance(hyper, dict):
        raise FormatError(path, "missing field 'hyperparameters'", expected=f"the {cls.__name__} hyper-parameters")
    try:
        est = cls(**hyper)
    except TypeError as exc:
        raise FormatError(path, f"hyperparameters do not fit {cls.__name__} ({exc})") from None
    try:
        spec = spec_from_info(info)
    except (ConfigError, LayoutMismatchError) as exc:
        raise FormatError(path, str(exc)) from None
    est.spec_ = spec
    est.window_ = int(info["window"])
    est.n_channels_ = len(info["channels"])
    est.input_mean_ = np.asarray(info["input_norm"]["mean"], np.float64)
    est.input_std_ = np.asarray(info["input_norm"]["std"], np.float64)
    est.output_mean_ = np.asarray(info["output_norm"]["mean"], np.float64)
    est.output_std_ = np.asarray(info["output_norm"]["std"], np.float64)
    est.training_info_ = dict(info.get("training", {}) or {})
    if _is_torch(est):
        import torch

        try:
            est._restore_net({k: torch.from_numpy(np.array(v)) for k, v in mf.arrays.items()})
        except (RuntimeError, ValueError) as exc:
            raise FormatError(directory / info["files"]["weights"], f"weights do not fit the {cls.__name__} "
                              f"({str(exc).splitlines()[0]})") from None
    else:
        est.arrays_ = mf.arrays
    est.model_info_ = info
    cal = mf.calibration
    if cal is not None:  # predict through the directory's input calibration, as every inference path does
        from softsense.learn.calibration import CalibratedModel, LogRCalibration

        rec = cal.to_record()
        return CalibratedModel(est, LogRCalibration.from_dict(rec), record=rec)
    return est


def check_compatible(model_info, *, channels: Sequence[str] | None, window: int | None,
                     sensor_rate: float | None, robot: str | None = None, target_type: str | None = None,
                     grid: Sequence[int] | None = None, layout_id: str | Sequence[str] | None = None,
                     what: str = "data") -> None:
    """Refuse data or a stream whose layout differs from the model's, naming both layouts.

    model_info : a model.json dict, a loaded estimator (its ``model_info_``) or a model directory;
    the other arguments and the error: :func:`softsense.modelfile.check_compatible`.
    """
    if isinstance(model_info, (str, Path)):
        model_info = read_model_info(model_info)
    elif not isinstance(model_info, Mapping):
        if not hasattr(model_info, "model_info_"):
            raise ConfigError("this estimator was not loaded from a model directory: pass its model.json dict")
        model_info = model_info.model_info_
    _fmt.check_compatible(model_info, channels=channels, window=window, sensor_rate=sensor_rate, robot=robot,
                          target_type=target_type, grid=grid, layout_id=layout_id, what=what)
