"""The model directory format: one reader that checks everything, one writer, one layout check.

A model directory (docs/architecture.md, "Model directory")::

    model.json           what the model is and how to feed it (fields below)
    weights.safetensors  lstm / fnn: float32 tensors (numpy_forward.py documents them); never a pickle
    weights.npz          mvlr / svr / svr-nystroem: numeric arrays, np.load(allow_pickle=False)
    model.onnx           lstm / fnn, optional: the same function as an ONNX graph (onnx_backend.py)

Version policy (one rule): ``format`` must be ``"softsense-model"`` and ``format_version`` an
integer in :data:`SUPPORTED_FORMAT_VERSIONS` (``1``, or ``2`` for a directory with an
``input_calibration`` record). Any other value, newer or older, a string or a float, is refused;
a change of the format that an old reader would misread gets a new number. A reader of version
1 only would predict a calibrated model without its calibration, so a directory with the record
is version 2 (:func:`write_model_dir` sets it), version 2 requires the record, and version 1
must not have one.

:func:`read_model` refuses, with one :class:`~softsense.errors.FormatError` naming the file and
what was expected, a directory where any of these fails:

* model.json is a JSON object with every required field of the right type: ``model_type`` one
  of :data:`MODEL_TYPES`, ``target_type`` one of :data:`TARGET_TYPES` with a matching ``grid``,
  ``window`` a positive integer, ``channels`` non-empty unique strings, ``channel_units`` one
  per channel, ``sensor_rate``/``marker_rate`` positive finite, ``target_names`` D unique
  strings, ``input_norm``/``output_norm`` finite with positive std (C and D entries);
* ``files`` names the weight file (``weights.safetensors`` for lstm/fnn, ``weights.npz``
  otherwise) and every listed file has a sha256 in ``files.sha256`` that matches the file
  (a missing hash is an error, not a skipped check);
* the weight file is what its name says: a safetensors header (a zip / ``torch.save`` file or
  a pickle is refused by its first bytes, never unpickled) or an npz of plain arrays (object
  arrays refused, ``allow_pickle=False``), not truncated;
* every array numeric (bool only for ``tanh_mask``), finite, with the name and shape the model
  type needs for C channels, window W, D outputs and the hidden size in model.json, and the
  normalisation arrays equal to model.json's, the npz's/safetensors' model type equal to
  ``model_type``;
* the model predicts finite values on 8 windows around its own input mean (finite weights
  such as 1e38 can still overflow);
* ``input_calibration``, when present (optional; :mod:`softsense.modelfile.calibration`), has
  the model's channels in order, finite gains > 0, offsets and pivots, a full scale > 1.

:func:`check_compatible` is the one layout check of a model against a data set or a stream
(channels, window, rate, robot, target type and grid, layout id).

This module imports only numpy, ``softsense.errors`` and ``softsense._io`` (safetensors on use).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softsense.errors import ConfigError, FormatError, LayoutMismatchError

__all__ = [
    "MODEL_FORMAT",
    "MODEL_FORMAT_VERSION",
    "CALIBRATED_FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "MODEL_TYPES",
    "TORCH_MODEL_TYPES",
    "TARGET_TYPES",
    "NPZ_FORMAT",
    "OWN_FILES",
    "ModelFile",
    "sha256_file",
    "n_outputs",
    "validate_info",
    "read_info",
    "read_weights",
    "read_model",
    "expected_arrays",
    "write_model_dir",
    "check_compatible",
    "describe_layout",
]

MODEL_FORMAT = "softsense-model"
MODEL_FORMAT_VERSION = 1
#: the format_version of a directory with an ``input_calibration`` record: a reader that predates
#: the record would predict without it, so such a directory must be refused by it
CALIBRATED_FORMAT_VERSION = 2
SUPPORTED_FORMAT_VERSIONS = (1, 2)
MODEL_TYPES = ("lstm", "fnn", "svr", "svr-nystroem", "mvlr")
TORCH_MODEL_TYPES = ("lstm", "fnn")
TARGET_TYPES = ("rigid", "bezier", "markers")
NPZ_FORMAT = "softsense-npz-model"
#: every file a model directory may hold (model.ts: TorchScript written before ONNX replaced it;
#: listed and hashed by old directories, never loaded)
OWN_FILES = ("model.json", "weights.safetensors", "weights.npz", "model.onnx", "model.ts")
_FILE_ROLES = {"weights": ("weights.safetensors", "weights.npz"), "onnx": ("model.onnx",),
               "torchscript": ("model.ts",)}
_SHA_RE = re.compile(r"[0-9a-f]{64}")
_NPZ_STRINGS = ("format", "model_type")


# ---------------------------------------------------------------------------------------------
# small checks
# ---------------------------------------------------------------------------------------------
def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def n_outputs(target_type: str, grid: Sequence[int], names: Sequence[str] | None = None) -> int:
    """D: 12 for rigid (R row-major, T), 3 (m+1)(n+1) for a bezier grid, the number of target
    names (3 per marker) for marker positions."""
    if target_type == "markers":
        return len(names) if isinstance(names, (list, tuple)) else 0
    return 12 if target_type == "rigid" else 3 * int(grid[0]) * int(grid[1])


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(float(v))


def _want(path: Path, cond: bool, message: str, expected: str | None = None) -> None:
    if not cond:
        raise FormatError(path, message, expected=expected)


def _num_list(path: Path, v: Any, n: int, what: str, *, positive: bool = False) -> list[float]:
    _want(path, isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v),
          f"{what} is {_short(v)}", f"a list of {n} finite numbers")
    if positive:
        _want(path, all(float(x) > 0 for x in v), f"{what} has entries <= 0", "positive standard deviations")
    return [float(x) for x in v]


def _short(v: Any) -> str:
    text = json.dumps(v) if not isinstance(v, np.ndarray) else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------------------------------
# model.json
# ---------------------------------------------------------------------------------------------
def validate_info(info: Any, path: str | Path = "model.json") -> dict[str, Any]:
    """Check a parsed model.json (see the module docstring); returns it as a dict.

    Raises :class:`FormatError` naming ``path`` and what was expected.
    """
    path = Path(path)
    _want(path, isinstance(info, dict), "not a JSON object", "a softsense model description")
    _want(path, info.get("format") == MODEL_FORMAT, f"format is {_short(info.get('format'))}",
          f'format "{MODEL_FORMAT}"')
    ver = info.get("format_version")
    _want(path, _is_int(ver) and ver in SUPPORTED_FORMAT_VERSIONS,
          f"format_version {_short(ver)} is not one this softsense reads",
          "format_version " + " or ".join(str(v) for v in SUPPORTED_FORMAT_VERSIONS))
    for key in ("model_type", "robot", "target_type", "grid", "target_names", "channels", "window",
                "sensor_rate", "marker_rate", "input_norm", "output_norm", "files"):
        _want(path, key in info, f"missing field {key!r}")
    mt = info["model_type"]
    _want(path, mt in MODEL_TYPES, f"unknown model_type {_short(mt)}", "one of " + ", ".join(MODEL_TYPES))
    _want(path, isinstance(info["robot"], str) and info["robot"] != "", f"robot is {_short(info['robot'])}",
          "a robot name")
    lid = info.get("layout_id")
    _want(path, lid is None or (isinstance(lid, str) and lid != ""), f"layout_id is {_short(lid)}",
          "a layout id string or null")
    tt = info["target_type"]
    _want(path, tt in TARGET_TYPES, f"unknown target_type {_short(tt)}", '"rigid", "bezier" or "markers"')
    grid = info["grid"]
    _want(path, isinstance(grid, list) and len(grid) == 2 and all(_is_int(g) for g in grid),
          f"grid is {_short(grid)}", "two integers")
    names = info["target_names"]
    if tt in ("rigid", "markers"):
        _want(path, grid == [0, 0], f"grid {grid} for a {tt} target", "[0, 0]")
    else:
        _want(path, min(grid) >= 2, f"bezier grid {grid} too small", "at least [2, 2]")
    d = n_outputs(tt, grid, names) if tt != "markers" or isinstance(names, list) else 0
    if tt == "markers":
        _want(path, isinstance(names, list) and len(names) > 0 and len(names) % 3 == 0,
              f"target_names is {_short(names)}", "3 names per marker (x, y, z)")
    _want(path, isinstance(names, list) and len(names) == d and all(isinstance(n, str) for n in names),
          f"target_names is {_short(names)}", f"{d} names for {tt} {grid}")
    _want(path, len(set(names)) == d, "target_names are not unique", f"{d} distinct names")
    ch = info["channels"]
    _want(path, isinstance(ch, list) and len(ch) > 0 and all(isinstance(c, str) and c for c in ch),
          f"channels is {_short(ch)}", "a non-empty list of channel names")
    dup = sorted({c for c in ch if ch.count(c) > 1})
    _want(path, not dup, f"channels are not unique ({', '.join(dup)} repeated)", "distinct channel names")
    c = len(ch)
    units = info.get("channel_units", ["counts"] * c)
    _want(path, isinstance(units, list) and len(units) == c and all(isinstance(u, str) for u in units),
          f"channel_units is {_short(units)}", f"{c} unit strings, one per channel")
    w = info["window"]
    _want(path, _is_int(w) and w >= 1, f"window is {_short(w)}", "a positive integer (samples per window)")
    for key in ("sensor_rate", "marker_rate"):
        _want(path, _is_num(info[key]) and float(info[key]) > 0, f"{key} is {_short(info[key])}",
              "a positive number of Hz")
    for key, n in (("input_norm", c), ("output_norm", d)):
        nm = info[key]
        _want(path, isinstance(nm, dict) and "mean" in nm and "std" in nm, f"{key} is {_short(nm)}",
              '{"mean": [...], "std": [...]}')
        _num_list(path, nm["mean"], n, f"{key}.mean")
        _num_list(path, nm["std"], n, f"{key}.std", positive=True)
    has_cal = info.get("input_calibration") is not None
    _want(path, has_cal == (ver == CALIBRATED_FORMAT_VERSION),
          f"format_version {ver} " + ("with" if has_cal else "without") + " an input_calibration record",
          f"format_version {CALIBRATED_FORMAT_VERSION} exactly for a model with input_calibration, "
          f"{MODEL_FORMAT_VERSION} otherwise")
    if has_cal:
        from softsense.modelfile.calibration import calibration_from_record

        calibration_from_record(info["input_calibration"], ch, path)
    arch = info.get("architecture", {})
    _want(path, isinstance(arch, dict), f"architecture is {_short(arch)}", "an object")
    if mt in TORCH_MODEL_TYPES and "hidden" in arch:
        _want(path, _is_int(arch["hidden"]) and arch["hidden"] >= 1, f"architecture.hidden is "
              f"{_short(arch['hidden'])}", "a positive integer")
    files = info["files"]
    _want(path, isinstance(files, dict) and isinstance(files.get("sha256"), dict),
          "files has no sha256 table", '"files": {"weights": NAME, "sha256": {NAME: HEX}}')
    want_weights = "weights.safetensors" if mt in TORCH_MODEL_TYPES else "weights.npz"
    _want(path, files.get("weights") == want_weights, f"files.weights is {_short(files.get('weights'))} "
          f"for model_type {mt}", f'"{want_weights}"')
    for role, name in files.items():
        if role == "sha256":
            continue
        _want(path, role in _FILE_ROLES and name in _FILE_ROLES[role], f"files.{role} is {_short(name)}",
              "; ".join(f"{r}: {' or '.join(n)}" for r, n in _FILE_ROLES.items()))
        if role in ("onnx", "torchscript"):
            _want(path, mt in TORCH_MODEL_TYPES, f"files.{role} for model_type {mt}", "lstm or fnn")
        sha = files["sha256"].get(name)
        _want(path, isinstance(sha, str) and _SHA_RE.fullmatch(sha) is not None,
              f"no sha256 for {name}" if sha is None else f"sha256 of {name} is {_short(sha)}",
              "a 64-digit lower-case hex sha256 for every listed file")
    return info


def read_info(directory: str | Path) -> dict[str, Any]:
    """The checked model.json of a model directory (weights not read)."""
    directory = Path(directory)
    path = directory / "model.json"
    if directory.exists() and not directory.is_dir():
        raise FormatError(directory, "is a file, not a model directory", expected="a folder with model.json")
    if not path.is_file():
        raise FormatError(path, "model.json not found: not a softsense model directory")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, f"cannot read model.json ({exc})") from None
    try:
        info = json.loads(text)  # NaN/Infinity literals parse; every field that matters is checked finite
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise FormatError(path, f"not valid JSON ({exc})") from None
    return validate_info(info, path)


def _finite_json(obj: Any) -> Any:
    """``obj`` with non-finite floats replaced by None (standard JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_json(v) for v in obj]
    return obj


# ---------------------------------------------------------------------------------------------
# weights
# ---------------------------------------------------------------------------------------------
def expected_arrays(info: Mapping[str, Any], arrays: Mapping[str, np.ndarray] | None = None
                    ) -> dict[str, tuple[int, ...]]:
    """Array name -> required shape for a model.json (sizes the arrays define themselves, the
    number of support vectors S, Nystroem components K or hidden units H when model.json does
    not give it, are read from ``arrays``)."""
    mt = info["model_type"]
    c, w = len(info["channels"]), int(info["window"])
    d = n_outputs(info["target_type"], info["grid"], info["target_names"])
    a = arrays or {}
    common = {"input_mean": (c,), "input_std": (c,), "output_mean": (d,), "output_std": (d,)}

    def size(name: str, axis: int, default: int = -1) -> int:
        v = a.get(name)
        return int(v.shape[axis]) if v is not None and v.ndim > axis else default

    if mt in TORCH_MODEL_TYPES:
        arch = info.get("architecture", {}) or {}
        if mt == "fnn":
            h = int(arch.get("hidden", size("hidden.weight", 0)))
            layer = {"hidden.weight": (h, w * c), "hidden.bias": (h,)}
        else:
            h = int(arch.get("hidden", size("lstm.weight_hh_l0", 1)))
            layer = {"lstm.weight_ih_l0": (4 * h, c), "lstm.weight_hh_l0": (4 * h, h),
                     "lstm.bias_ih_l0": (4 * h,), "lstm.bias_hh_l0": (4 * h,)}
        return {**common, "tanh_mask": (d,), **layer, "head.weight": (d, h), "head.bias": (d,)}
    npz = {**common, "format": (), "model_type": (), "window": ()}
    f = w * c
    if mt == "mvlr":
        return {**npz, "coef": (d, f), "intercept": (d,)}
    if mt == "svr":
        s = size("support_vectors", 0)
        return {**npz, "support_vectors": (s, f), "dual_coef": (d, s), "intercept": (d,), "gamma": ()}
    k = size("components", 0)
    return {**npz, "components": (k, f), "normalization": (k, k), "gamma": (), "coef": (d, k), "intercept": (d,)}


def _sniff(path: Path, head: bytes, want: str) -> None:
    """Refuse a weight file by its first bytes when it is not ``want`` (never unpickle it)."""
    if want == "safetensors":
        n = int.from_bytes(head[:8], "little") if len(head) >= 8 else -1
        if len(head) >= 9 and head[8:9] == b"{" and 2 <= n <= path.stat().st_size - 8:
            return
        if head[:4] == b"PK\x03\x04":
            raise FormatError(path, "is a zip archive (the torch.save format, which holds a pickle), "
                                    "not safetensors; refusing to open it", expected="a safetensors file")
        if head[:1] == b"\x80":
            raise FormatError(path, "is a Python pickle, not safetensors; refusing to open it",
                              expected="a safetensors file")
        raise FormatError(path, "no safetensors header (truncated or another format)",
                          expected="8-byte header length + JSON header + tensor data")
    if head[:4] != b"PK\x03\x04":
        what = "a Python pickle" if head[:1] == b"\x80" else "not a zip archive"
        raise FormatError(path, f"is {what}", expected="an npz archive of numeric arrays")


def _load_safetensors(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    try:
        from safetensors import safe_open
    except ImportError:  # pragma: no cover - a dependency of softsense
        raise FormatError(path, "reading safetensors needs the safetensors package") from None
    try:
        arrays = {}
        with safe_open(str(path), framework="numpy") as fh:
            meta = dict(fh.metadata() or {})
            for k in fh.keys():
                arrays[k] = fh.get_tensor(k)
    except FormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - safetensors raises several types for bad files
        raise FormatError(path, f"cannot read safetensors ({exc})", expected="a complete safetensors file") from None
    return arrays, meta


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            for k in npz.files:
                try:
                    arrays[k] = np.asarray(npz[k])
                except ValueError as exc:
                    if "pickle" in str(exc) or "bject" in str(exc):
                        raise FormatError(path, f"array {k!r} is an object array (would need a pickle); "
                                                "refusing it", expected="numeric arrays") from None
                    raise
    except FormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise FormatError(path, f"cannot read npz ({exc})", expected="a complete npz archive of numeric arrays") from None
    return arrays


def read_weights(directory: str | Path, info: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The checked weight arrays of a model directory whose model.json is ``info`` (validated).

    Returns name -> numpy array (as stored: float32 for safetensors, float64 for npz; tanh_mask
    bool; npz ``format``/``model_type`` 0-d str, ``window``/``gamma`` 0-d).
    """
    directory = Path(directory)
    name = info["files"]["weights"]
    path = directory / name
    _check_sha(directory, info, name)
    with open(path, "rb") as fh:
        head = fh.read(16)
    mt = info["model_type"]
    if mt in TORCH_MODEL_TYPES:
        _sniff(path, head, "safetensors")
        arrays, meta = _load_safetensors(path)
        if "model_type" in meta and meta["model_type"] != mt:
            raise FormatError(path, f"weights are of a {meta['model_type']} model; model.json says {mt}",
                              expected=f"{mt} weights")
    else:
        _sniff(path, head, "npz")
        arrays = _load_npz(path)
    _check_arrays(path, info, arrays)
    return arrays


def _check_sha(directory: Path, info: Mapping[str, Any], name: str) -> None:
    path = directory / name
    if not path.is_file():
        raise FormatError(path, "listed in model.json but missing")
    want = info["files"]["sha256"][name]
    if sha256_file(path) != want:
        raise FormatError(path, "does not match model.json (sha256 differs: changed or truncated)",
                          expected=f"sha256 {want[:12]}...")


def _check_arrays(path: Path, info: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    mt = info["model_type"]
    stored = arrays.get("model_type")
    if mt not in TORCH_MODEL_TYPES and isinstance(stored, np.ndarray) and stored.dtype.kind == "U" \
            and stored.shape == () and str(stored) != mt:
        raise FormatError(path, f"weights are of a {str(stored)!r} model; model.json says {mt}",
                          expected=f"{mt} weights")
    shapes = expected_arrays(info, arrays)
    missing = [k for k in shapes if k not in arrays]
    if missing:
        raise FormatError(path, f"arrays missing: {', '.join(missing)}", expected=f"the arrays of a {mt} model")
    extra = sorted(set(arrays) - set(shapes))
    if extra:
        raise FormatError(path, f"unexpected arrays: {', '.join(extra)}", expected=f"only the arrays of a {mt} model")
    for k, shape in shapes.items():
        a = arrays[k]
        kind = a.dtype.kind
        if k in _NPZ_STRINGS:
            ok = kind == "U" and a.shape == ()
            _want(path, ok, f"array {k!r} is {a.dtype} {a.shape}", "a 0-d string")
            continue
        if k == "tanh_mask":
            _want(path, kind == "b", f"array 'tanh_mask' has dtype {a.dtype}", "bool")
        else:
            _want(path, kind in "iuf", f"array {k!r} has dtype {a.dtype}", "a real number dtype")
        _want(path, a.shape == shape, f"array {k!r} has shape {a.shape}",
              f"{shape} for {len(info['channels'])} channels, window {info['window']}, "
              f"{n_outputs(info['target_type'], info['grid'], info['target_names'])} outputs")
        if kind == "f":
            bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
            _want(path, bad == 0, f"array {k!r} has {bad} NaN or infinite values", "finite weights")
    if mt not in TORCH_MODEL_TYPES:
        _want(path, str(arrays["format"]) == NPZ_FORMAT, f"format array is {str(arrays['format'])!r}",
              f'"{NPZ_FORMAT}"')
        _want(path, str(arrays["model_type"]) == mt, f"weights are of a {str(arrays['model_type'])!r} model; "
              f"model.json says {mt}", f"{mt} weights")
        _want(path, int(arrays["window"]) == int(info["window"]), f"window array is {int(arrays['window'])}",
              f"{info['window']} as in model.json")
        if "gamma" in arrays:
            _want(path, float(arrays["gamma"]) > 0, "gamma <= 0", "a positive kernel width")
    for key, stem in (("input_norm", "input"), ("output_norm", "output")):
        for part in ("mean", "std"):
            a = np.asarray(arrays[f"{stem}_{part}"], np.float64)
            j = np.asarray(info[key][part], np.float64)
            _want(path, bool(np.allclose(a, j, rtol=1e-6, atol=0.0)),
                  f"{stem}_{part} differs from model.json's {key}.{part}", "the same normalisation")
    std_ok = all(bool(np.all(np.asarray(arrays[k]) > 0)) for k in ("input_std", "output_std"))
    _want(path, std_ok, "a normalisation std is <= 0", "positive standard deviations")
    if mt in TORCH_MODEL_TYPES:
        tanh = info.get("architecture", {}).get("tanh_outputs")
        if tanh is not None:
            _want(path, sorted(np.flatnonzero(arrays["tanh_mask"]).tolist()) == sorted(tanh),
                  "tanh_mask differs from model.json's architecture.tanh_outputs", "the same outputs")


@dataclass(frozen=True)
class ModelFile:
    """A checked model directory.

    directory : the folder; info : its model.json (checked); arrays : the weight arrays (checked,
    see :func:`read_weights`); onnx_path : model.onnx when model.json lists it (sha256 checked)
    """

    directory: Path
    info: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(repr=False)
    onnx_path: Path | None = None

    @property
    def model_type(self) -> str:
        return self.info["model_type"]

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.info["channels"])

    @property
    def window(self) -> int:
        return int(self.info["window"])

    @property
    def n_channels(self) -> int:
        return len(self.info["channels"])

    @property
    def n_outputs(self) -> int:
        return n_outputs(self.info["target_type"], self.info["grid"], self.info["target_names"])

    @property
    def calibration(self):
        """The checked input calibration (:class:`softsense.modelfile.calibration.InputCalibration`)
        of model.json's ``input_calibration``, or None (directories without one)."""
        from softsense.modelfile.calibration import calibration_of

        return calibration_of(self.info, self.directory / "model.json")


def _check_finite_predictions(path: Path, info: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    """Finite weights can still overflow (e.g. 1e38): predict 8 windows around the input mean."""
    from softsense.modelfile.numpy_forward import make_predictor

    mean = np.asarray(info["input_norm"]["mean"], np.float64)
    std = np.asarray(info["input_norm"]["std"], np.float64)
    z = np.random.default_rng(12345).standard_normal((8, int(info["window"]), mean.shape[0]))
    with np.errstate(all="ignore"):
        y = make_predictor(arrays, info["model_type"])(mean + z * std)
    _want(path, bool(np.isfinite(y).all()), "the weights give NaN or infinite predictions on windows around "
          "the model's input mean", "weights whose outputs are finite")


def read_model(directory: str | Path) -> ModelFile:
    """Read and check a whole model directory (model.json, the weights, every listed file's sha256).

    Raises :class:`FormatError` (naming the file and what was expected) for anything amiss.
    """
    directory = Path(directory)
    info = read_info(directory)
    arrays = read_weights(directory, info)
    onnx_path = None
    _check_finite_predictions(directory / info["files"]["weights"], info, arrays)
    for role in ("onnx", "torchscript"):
        name = info["files"].get(role)
        if name is not None:
            _check_sha(directory, info, name)
            if role == "onnx":
                onnx_path = directory / name
    return ModelFile(directory, info, arrays, onnx_path)


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def _save_weights(path: Path, arrays: Mapping[str, np.ndarray], model_type: str) -> None:
    if model_type in TORCH_MODEL_TYPES:
        from safetensors.numpy import save_file

        save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path),
                  metadata={"format": "softsense-weights", "model_type": model_type})
    else:
        with open(path, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})


def write_model_dir(directory: str | Path, info: Mapping[str, Any], arrays: Mapping[str, np.ndarray], *,
                    extra: Mapping[str, Callable[[Path], bool]] | None = None) -> Path:
    """Write a model directory atomically and check it by reading it back.

    Parameters
    ----------
    directory : the folder to write; an existing *model* directory is replaced, a folder that
        holds anything else is refused (:class:`ConfigError`)
    info : model.json without ``files`` (it is filled in: weight file name and sha256 of every file)
    arrays : the weight arrays (see :func:`expected_arrays`); safetensors for lstm/fnn, npz otherwise
    extra : role -> writer ``(path) -> bool`` of optional files (``"onnx"``: model.onnx); a
        writer returning False writes nothing

    The folder is assembled in a temporary sibling, read back with :func:`read_model` and renamed
    into place, so a failure leaves no partial model. Returns the directory.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ConfigError(f"{directory} exists and is not a directory")
    if directory.is_dir():
        foreign = [p.name for p in directory.iterdir() if p.name not in OWN_FILES]
        if foreign:
            raise ConfigError(f"{directory} holds files that are not part of a model directory "
                              f"({', '.join(sorted(foreign)[:5])}): refusing to replace it")
    mt = info["model_type"]
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".part", dir=directory.parent))
    try:
        weights = "weights.safetensors" if mt in TORCH_MODEL_TYPES else "weights.npz"
        _save_weights(tmp / weights, arrays, mt)
        files: dict[str, Any] = {"weights": weights}
        for role, writer in (extra or {}).items():
            name = _FILE_ROLES[role][0]
            if writer(tmp / name):
                files[role] = name
        files["sha256"] = {name: sha256_file(tmp / name) for r, name in files.items()}
        meta = _finite_json(dict(info))
        meta["format_version"] = (CALIBRATED_FORMAT_VERSION if meta.get("input_calibration") is not None
                                  else MODEL_FORMAT_VERSION)
        meta["files"] = files
        text = json.dumps(meta, indent=1, sort_keys=True, allow_nan=False)
        (tmp / "model.json").write_text(text + "\n", encoding="utf-8")
        read_model(tmp)  # what we wrote must pass our own reader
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


# ---------------------------------------------------------------------------------------------
# layout compatibility
# ---------------------------------------------------------------------------------------------
def _fmt_channels(channels: Sequence[str]) -> str:
    """'[LDR01..LDR12]' for a consecutive numbered run, else the explicit list."""
    ch = [str(c) for c in channels]
    if len(ch) >= 3:
        parts = [re.fullmatch(r"(.*?)(\d+)", c) for c in ch]
        if all(parts):
            prefixes = {p.group(1) for p in parts}
            nums = [int(p.group(2)) for p in parts]
            widths = {len(p.group(2)) for p in parts}
            if len(prefixes) == 1 and len(widths) == 1 and nums == list(range(nums[0], nums[0] + len(nums))):
                return f"[{ch[0]}..{ch[-1]}]"
    return "[" + ", ".join(ch) + "]"


def describe_layout(*, channels=None, window=None, sensor_rate=None, robot=None, target_type=None,
                    grid=None, layout_id=None) -> str:
    """One-line description of a layout, e.g. 'channels [LDR01..LDR12] at 1000 Hz, window 10'."""
    parts = []
    if channels is not None:
        s = f"channels {_fmt_channels(channels)}"
        if sensor_rate is not None:
            s += f" at {float(sensor_rate):g} Hz"
        parts.append(s)
    elif sensor_rate is not None:
        parts.append(f"sensor rate {float(sensor_rate):g} Hz")
    if window is not None:
        parts.append(f"window {int(window)}")
    if robot is not None:
        parts.append(f"robot {robot!r}")
    if target_type is not None:
        t = str(target_type)
        if grid is not None and tuple(int(g) for g in grid) != (0, 0):
            t += f" {int(grid[0])}x{int(grid[1])}"
        parts.append(f"targets {t}")
    if layout_id is not None:
        parts.append(f"layout {layout_id!r}")
    return ", ".join(parts)


def check_compatible(model_info: Mapping[str, Any], *, channels: Sequence[str] | None = None,
                     window: int | None = None, sensor_rate: float | None = None, robot: str | None = None,
                     target_type: str | None = None, grid: Sequence[int] | None = None,
                     layout_id: str | Sequence[str] | None = None, what: str = "data") -> None:
    """Refuse data or a stream whose layout differs from the model's, naming both layouts.

    Parameters
    ----------
    model_info : a (checked) model.json dict
    channels : channel names of the data, in order (must equal the model's, same order)
    window : samples per window of the data
    sensor_rate : sensor sample rate of the data, Hz (equal within 1e-6 relative)
    robot, target_type, grid : compared when given (None: not checked)
    layout_id : the data's sensor layout id, or the ids of the captures it came from; compared
        when both sides know one (a model without layout_id cannot be checked)
    what : how to call the other side in the message ("data", "stream", ...)

    Raises
    ------
    LayoutMismatchError, e.g. "model expects channels [LDR01..LDR12] at 1000 Hz, window 10; data
    has channels [LDR01..LDR08] at 1000 Hz, window 10 (differs in channels)".
    """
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
    ids = None
    if layout_id is not None:
        ids = [layout_id] if isinstance(layout_id, str) else [str(x) for x in layout_id]
        if m.get("layout_id") is not None and ids and any(i != m["layout_id"] for i in ids):
            bad.append("layout_id")
    if not bad:
        return
    show_targets = any(k in bad for k in ("target_type", "grid"))
    show_layout = "layout_id" in bad
    model_side = describe_layout(
        channels=m["channels"], window=m["window"], sensor_rate=m["sensor_rate"],
        robot=m.get("robot") if robot is not None else None,
        target_type=m.get("target_type") if (target_type is not None or show_targets) else None,
        grid=m.get("grid") if (target_type is not None or show_targets) else None,
        layout_id=m.get("layout_id") if show_layout else None)
    data_side = describe_layout(
        channels=channels, window=window, sensor_rate=sensor_rate, robot=robot,
        target_type=(target_type if target_type is not None else (m.get("target_type") if grid is not None else None)),
        grid=grid, layout_id=(", ".join(ids) if show_layout and ids else None))
    raise LayoutMismatchError(f"model expects {model_side}; {what} has {data_side} (differs in {', '.join(bad)})")
