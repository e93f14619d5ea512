"""C3D files (via ezc3d): points and analogs of one trial.

Reading: points ``(4, M, T)`` become ``Markers.positions (T, M, 3)`` in metres (POINT:UNITS
``mm``/``cm``/``m``); a point is missing (NaN) where ezc3d reports NaN or its residual is
negative (the C3D convention for an invalid sample). The first frame is the header's
(0-based) first frame + 1, the Nexus convention. Analog labels, units (ANALOG:UNITS) and
rates are kept; analog ``t0 = (first_frame - 1) / point_rate``.

Devices: a file written by softsense keeps exact device and channel names in the parameter
group ``SOFTSENSE`` (``DEVICES``, ``CHANNELS``, ``FIRST_FRAME``, ``METADATA`` = JSON string).
A Nexus file describes each channel as ``"Device::Sub device [i,j]"`` with label
``"Name.Channel"``: the device becomes ``"Device - Sub device"`` and the channel name the part
after the last ``.`` (as in the Nexus CSV). Otherwise all channels belong to one device
``"C3D analog"``. The original labels of a foreign file are kept in
``metadata["c3d"]["analog_labels"]``; match channels by name, never by position.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from softsense import __version__
from softsense._io import atomic_path
from softsense.capture.types import Analogs, Capture, Markers
from softsense.errors import FormatError
from softsense.provenance import to_json

__all__ = ["read_c3d", "write_c3d", "is_c3d", "C3D_DEFAULT_DEVICE"]

C3D_DEFAULT_DEVICE = "C3D analog"
_UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_NEXUS_DESC = re.compile(r"^(?P<dev>.*?)::(?P<sub>.*?)\s*(\[[^\]]*\])?\s*$")


def _metadata_chunks(metadata: Any) -> list[str]:
    """Metadata as compact JSON cut into C3D strings of <= 255 characters.

    C3D pads the strings of a parameter with spaces (readers strip them), so no chunk may end
    in a space: compact JSON has spaces only inside strings, where they are escaped as
    ``\\u0020``.
    """
    text = json.dumps(json.loads(to_json(dict(metadata))), separators=(",", ":"), sort_keys=True)
    text = text.replace(" ", "\\u0020")
    chunks = [text[i:i + 255] for i in range(0, len(text), 255)] or ["{}"]
    if len(chunks) > 255:
        raise ValueError(f"metadata too large for a C3D parameter ({len(text)} characters, at most 65025)")
    return chunks


def _check_structure(path: Path) -> None:
    """Walk the C3D header and parameter section; FormatError where they are inconsistent.

    ezc3d (C++) can crash the process on a corrupted parameter section, so the structure is
    checked in Python first: every entry's name, offset, type, dimensions and description
    must lie inside the parameter section, description lengths must be < 128 (ezc3d reads
    them as signed bytes), group ids must be unique and every parameter must belong to a group.
    """
    import struct

    data = path.read_bytes()
    if len(data) < 512:
        raise FormatError(path, "C3D file shorter than its 512-byte header", expected="a C3D header block")
    pblock = data[0]
    if pblock < 2:
        raise FormatError(path, f"C3D parameter block number {pblock}", expected=">= 2")
    start = (pblock - 1) * 512
    if start + 4 > len(data):
        raise FormatError(path, "C3D file truncated before its parameter section")
    proc = data[start + 3]
    if proc not in (84, 85, 86):
        raise FormatError(path, f"C3D processor type {proc}", expected="84 (Intel), 85 (DEC) or 86 (MIPS)")
    end = min(len(data), start + max(1, data[start + 2]) * 512)
    i16 = ">h" if proc == 86 else "<h"
    groups: set[int] = set()
    groups_seen: set[int] = set()
    group_names: dict[str, int] = {}
    entries: dict[tuple[int, str], tuple[int, list[int], int]] = {}
    params: list[tuple[int, int]] = []
    pos = start + 4
    while True:
        if pos + 2 > end:
            raise FormatError(path, f"C3D parameter section runs past its end at byte {pos}")
        nchars = abs(struct.unpack_from("b", data, pos)[0])
        gid = struct.unpack_from("b", data, pos + 1)[0]
        if nchars == 0:
            break
        name_end = pos + 2 + nchars
        if name_end + 2 > end:
            raise FormatError(path, f"C3D parameter name runs past the section at byte {pos}")
        nxt = struct.unpack_from(i16, data, name_end)[0]
        body = name_end + 2
        stop = name_end + nxt if nxt > 0 else end
        if nxt < 0 or stop > end or (nxt > 0 and stop <= body):
            raise FormatError(path, f"C3D parameter entry at byte {pos} has a bad offset {nxt}")
        if gid < 0:
            groups.add(-gid)
            if body + 1 > stop or data[body] > 127 or body + 1 + data[body] > stop:
                raise FormatError(path, f"C3D group entry at byte {pos} overruns its offset")
            if -gid in groups_seen:
                raise FormatError(path, f"C3D group id {-gid} defined twice (byte {pos})")
            groups_seen.add(-gid)
            group_names[data[pos + 2:name_end].decode("latin-1").upper()] = -gid
        elif gid > 0:
            if body + 2 > stop:
                raise FormatError(path, f"C3D parameter entry at byte {pos} overruns its offset")
            typ = struct.unpack_from("b", data, body)[0]
            ndim = data[body + 1]
            if typ not in (-1, 1, 2, 4) or ndim > 7 or body + 2 + ndim > stop:
                raise FormatError(path, f"C3D parameter at byte {pos}: type {typ}, {ndim} dimensions")
            size = abs(typ)
            for d in data[body + 2:body + 2 + ndim]:
                size *= d
            dend = body + 2 + ndim + size
            if dend + 1 > stop or data[dend] > 127 or dend + 1 + data[dend] > stop:
                raise FormatError(path, f"C3D parameter at byte {pos}: data overruns the entry")
            params.append((pos, gid))
            pname = data[pos + 2:name_end].decode("latin-1").upper()
            entries[(gid, pname)] = (typ, list(data[body + 2:body + 2 + ndim]), body + 2 + ndim)
        else:
            raise FormatError(path, f"C3D parameter entry at byte {pos} has group id 0")
        if nxt == 0:
            break
        pos = stop
    for at, gid in params:
        if gid not in groups:
            raise FormatError(path, f"C3D parameter at byte {at} belongs to no group (id {gid})")
    # ezc3d scales analogs with ANALOG:SCALE and ANALOG:OFFSET and crashes when they are absent
    # or shorter than ANALOG:USED.
    analog_per_frame = struct.unpack_from(i16, data, 4)[0]
    if analog_per_frame:
        g = group_names.get("ANALOG")
        used = entries.get((g, "USED")) if g else None
        if used is None or used[0] != 2 or used[2] + 2 > end:
            raise FormatError(path, "C3D file has analog data but no ANALOG:USED", expected="ANALOG:USED (int)")
        n_used = struct.unpack_from(i16, data, used[2])[0]
        for name in ("SCALE", "OFFSET"):
            e = entries.get((g, name))
            count = 1
            for d in (e[1] if e else []):
                count *= d
            if e is None or count < n_used or e[0] == -1:
                raise FormatError(path, f"C3D ANALOG:{name} is missing or shorter than ANALOG:USED = {n_used}",
                                  expected=f"{n_used} numeric values")


def is_c3d(path: str | Path) -> bool:
    """True if the file looks like a C3D file (byte 2 of the header is 0x50; never raises)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(2)
        return len(head) == 2 and head[1] == 0x50
    except OSError:
        return False


def _param(params: Any, group: str, name: str) -> Any:
    try:
        return params[group][name]["value"]
    except (KeyError, TypeError):
        return None


def read_c3d(path: str | Path) -> Capture:
    """Read a C3D file into a :class:`Capture`.

    Returns markers ``positions (T, M, 3) float64, metres, lab frame, NaN = missing`` and
    analogs ``samples (T_a, C) float64`` in ANALOG:UNITS; :class:`FormatError` if the file is
    not a readable C3D.
    """
    import ezc3d

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "no such file")
    if not is_c3d(path):
        raise FormatError(path, "not a C3D file", line=None, expected="a C3D header (byte 2 = 0x50)")
    _check_structure(path)
    try:
        c = ezc3d.c3d(str(path), extract_forceplat_data=False)
    except Exception as exc:  # noqa: BLE001 - ezc3d raises RuntimeError/IndexError/... on bad files
        raise FormatError(path, f"unreadable C3D: {exc}") from exc
    params = c["parameters"]
    soft = "SOFTSENSE" in params
    md: dict[str, Any] = {}
    if soft and _param(params, "SOFTSENSE", "METADATA") is not None:
        try:
            raw = _param(params, "SOFTSENSE", "METADATA")
            md = json.loads("".join(raw) if isinstance(raw, (list, tuple)) else raw)
        except (json.JSONDecodeError, TypeError) as exc:
            raise FormatError(path, f"bad SOFTSENSE:METADATA: {exc}", expected="a JSON string") from exc
    rate_v = _param(params, "POINT", "RATE")
    point_rate = float(np.asarray(rate_v).reshape(-1)[0]) if rate_v is not None and np.size(rate_v) else 0.0
    ff = _param(params, "SOFTSENSE", "FIRST_FRAME") if soft else None
    first_frame = int(np.asarray(ff).reshape(-1)[0]) if ff is not None and np.size(ff) else int(c["header"]["points"]["first_frame"]) + 1

    markers = None
    pts = np.asarray(c["data"]["points"], dtype=np.float64)
    if pts.ndim == 3 and pts.shape[1] > 0 and pts.shape[2] > 0:
        labels = list(_param(params, "POINT", "LABELS") or [])
        units = (_param(params, "POINT", "UNITS") or ["mm"])
        unit = str(units[0]).strip() if len(units) else "mm"
        if unit not in _UNIT_SCALE:
            raise FormatError(path, f"unknown POINT:UNITS {unit!r}", expected="mm, cm or m")
        pos = pts[:3].transpose(2, 1, 0) * _UNIT_SCALE[unit]
        res = c["data"].get("meta_points", {}).get("residuals")
        if res is not None and np.shape(res)[1:] == pts.shape[1:]:
            bad = (np.asarray(res)[0] < 0).T  # (T, M)
            pos[bad] = np.nan
        if len(labels) < pts.shape[1]:
            labels += [f"point{i + 1}" for i in range(len(labels), pts.shape[1])]
        if not point_rate > 0:
            raise FormatError(path, "POINT:RATE is missing or not positive")
        try:
            markers = Markers(pos, tuple(str(n).strip() for n in labels[:pts.shape[1]]), point_rate, first_frame)
        except ValueError as exc:
            raise FormatError(path, f"bad points: {exc}") from exc

    analogs = None
    an = np.asarray(c["data"]["analogs"], dtype=np.float64)
    if an.ndim == 3 and an.shape[1] > 0 and an.shape[2] > 0:
        n_ch = an.shape[1]
        labels = [str(s).strip() for s in (_param(params, "ANALOG", "LABELS") or [])]
        labels += [f"analog{i + 1}" for i in range(len(labels), n_ch)]
        labels = labels[:n_ch]
        units_v = [str(s).strip() for s in (_param(params, "ANALOG", "UNITS") or [])]
        units = units_v[:n_ch] if len(units_v) >= n_ch else units_v + [""] * (n_ch - len(units_v))
        descs = [str(s).strip() for s in (_param(params, "ANALOG", "DESCRIPTIONS") or [])]
        devices = _param(params, "SOFTSENSE", "DEVICES") if soft else None
        channels = _param(params, "SOFTSENSE", "CHANNELS") if soft else None
        if devices is not None and channels is not None and len(devices) == n_ch and len(channels) == n_ch:
            devices = [str(d) for d in devices]
            channels = [str(ch) for ch in channels]
        elif len(descs) >= n_ch and all(_NEXUS_DESC.match(d) and "::" in d for d in descs[:n_ch]):
            devices, channels = [], []
            for lab, d in zip(labels, descs):
                mt = _NEXUS_DESC.match(d)
                devices.append(f"{mt.group('dev').strip()} - {mt.group('sub').strip()}")
                channels.append(lab.rsplit(".", 1)[-1])
            md.setdefault("c3d", {})["analog_labels"] = labels
        else:
            devices, channels = [C3D_DEFAULT_DEVICE] * n_ch, labels
            if not soft:
                md.setdefault("c3d", {})["analog_labels"] = labels
        arate_v = _param(params, "ANALOG", "RATE")
        arate = float(np.asarray(arate_v).reshape(-1)[0]) if arate_v is not None and np.size(arate_v) else 0.0
        if not arate > 0:
            raise FormatError(path, "ANALOG:RATE is missing or not positive")
        fr = point_rate if point_rate > 0 else arate
        analogs = Analogs(an[0].T, tuple(channels), tuple(devices), tuple(units), arate, (first_frame - 1) / fr)
    if markers is None and analogs is None:
        raise FormatError(path, "C3D file holds neither points nor analogs")
    return Capture(markers=markers, analogs=analogs, metadata=md, source=str(path))


def write_c3d(capture: Capture, path: str | Path, *, frame_rate: float | None = None) -> Path:
    """Write a capture as C3D (points in mm, float); metadata in ``SOFTSENSE:METADATA`` (JSON).

    The analog rate must be an integer multiple ``k`` of the marker rate, analogs must start
    at the first marker frame and hold ``k x n_frames`` samples. An analogs-only capture is
    written with point rate ``frame_rate`` (default: the analog rate) and no points.
    Written atomically; returns ``path``.
    """
    import ezc3d

    path = Path(path)
    mk, an = capture.markers, capture.analogs
    if mk is None and an is None:
        raise ValueError("capture has neither markers nor analogs")
    point_rate = mk.rate if mk is not None else float(frame_rate or an.rate)
    first_frame = mk.first_frame if mk is not None else int(round(an.t0 * point_rate)) + 1
    c = ezc3d.c3d()
    p = c["parameters"]
    p["POINT"]["RATE"]["value"] = [point_rate]
    p["POINT"]["UNITS"]["value"] = ["mm"]
    if mk is not None:
        t, m = mk.n_frames, len(mk.names)
        pts = np.ones((4, m, t))
        pts[:3] = mk.positions.transpose(2, 1, 0) * 1e3
        miss = mk.missing.T  # (M, T)
        pts[:3, miss] = np.nan
        p["POINT"]["LABELS"]["value"] = tuple(mk.names)
        res = np.zeros((1, m, t))
        res[0, miss] = -1.0
        c["data"]["points"] = pts
        c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, m, t), dtype=bool)}
    if an is not None:
        ratio = an.rate / point_rate
        k = int(round(ratio))
        if k < 1 or abs(ratio - k) > 1e-9 * ratio:
            raise ValueError(f"analog rate {an.rate:g} Hz is not an integer multiple of {point_rate:g} Hz")
        if abs(an.t0 - (first_frame - 1) / point_rate) > 1e-9:
            raise ValueError("analogs must start at the first marker frame (t0 mismatch)")
        if mk is not None and an.n_samples != k * mk.n_frames:
            raise ValueError(f"{an.n_samples} analog samples for {mk.n_frames} frames x {k}")
        if mk is None:
            if an.n_samples % k:
                raise ValueError(f"{an.n_samples} analog samples are not a multiple of {k}")
            c["data"]["points"] = np.ones((4, 0, an.n_samples // k))
        p["ANALOG"]["RATE"]["value"] = [an.rate]
        p["ANALOG"]["LABELS"]["value"] = tuple(an.labels)
        p["ANALOG"]["DESCRIPTIONS"]["value"] = tuple(an.devices)
        p["ANALOG"]["UNITS"]["value"] = tuple(an.units)
        c["data"]["analogs"] = an.samples.T[np.newaxis]
        c.add_parameter("SOFTSENSE", "DEVICES", list(an.devices))
        c.add_parameter("SOFTSENSE", "CHANNELS", list(an.channels))
    c.add_parameter("SOFTSENSE", "FIRST_FRAME", [int(first_frame)])
    c.add_parameter("SOFTSENSE", "VERSION", __version__)
    c.add_parameter("SOFTSENSE", "METADATA", _metadata_chunks(capture.metadata))
    c["header"]["points"]["first_frame"] = max(0, int(first_frame) - 1)
    with atomic_path(path) as tmp:
        # ezc3d appends ".c3d" to a name that does not end in it: write there, then move.
        real = tmp.with_name(tmp.name + ".c3d")
        try:
            c.write(str(real))
            os.replace(real, tmp)
        finally:
            if real.exists():
                real.unlink()
    return path
