"""JSON-ready summaries of capture files and datasets (what ``softsense inspect`` shows)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from softsense.capture.dataset import SPLITS, read_dataset
from softsense.capture.io import read_capture, sniff_format
from softsense.capture.nexus import nexus_sections
from softsense.capture.types import Analogs, Capture, Markers

__all__ = ["summarize", "summarize_capture"]


def _markers_summary(m: Markers) -> dict[str, Any]:
    miss = m.missing
    return {
        "rate_hz": m.rate,
        "frames": m.n_frames,
        "first_frame": m.first_frame,
        "count": len(m.names),
        "names": list(m.names),
        "gaps": int(miss.sum()),
        "rows_with_gaps": int(miss.any(axis=1).sum()),
        "time_span_s": [m.t0, m.t0 + (m.n_frames - 1) / m.rate] if m.n_frames else None,
    }


def _analogs_summary(a: Analogs) -> dict[str, Any]:
    devices = list(dict.fromkeys(a.devices))
    return {
        "rate_hz": a.rate,
        "samples": a.n_samples,
        "channel_count": a.n_channels,
        "labels": list(a.labels),
        "devices": devices,
        "channels_per_device": {d: sum(1 for x in a.devices if x == d) for d in devices},
        "units": sorted(set(a.units)),
        "time_span_s": [a.t0, a.t0 + (a.n_samples - 1) / a.rate] if a.n_samples else None,
    }


def summarize_capture(capture: Capture) -> dict[str, Any]:
    """Markers and analogs summaries of an in-memory capture (``None`` for an absent stream)."""
    return {
        "markers": None if capture.markers is None else _markers_summary(capture.markers),
        "analogs": None if capture.analogs is None else _analogs_summary(capture.analogs),
    }


def summarize(path: str | Path) -> dict[str, Any]:
    """A JSON-ready description of one file.

    Captures: ``format``, ``sections``, ``markers`` (rate, frames, count, names, gaps =
    missing marker samples, rows_with_gaps, time span in s) and ``analogs`` (rate, samples,
    channel count, labels, devices, units, time span). HDF5 datasets: robot, target type,
    window, channels, episodes and windows per split. Raises FormatError for unreadable files.
    """
    path = Path(path)
    fmt = sniff_format(path)
    out: dict[str, Any] = {"path": str(path), "format": fmt}
    if fmt == "hdf5-dataset":
        ds = read_dataset(path)
        info = ds.info
        out.update({
            "sections": ["dataset"],
            "robot": info.robot,
            "target_type": info.target_type,
            "grid": list(info.grid),
            "window": info.window,
            "sensor_rate_hz": info.sensor_rate,
            "marker_rate_hz": info.marker_rate,
            "channels": list(info.channels),
            "targets": len(info.target_names),
            "markers": list(info.marker_names),
            "episodes": {s: sum(1 for e in ds.episodes if e.split == s) for s in SPLITS},
            "windows": ds.split_sizes(),
        })
        return out
    cap = read_capture(path)
    if fmt == "nexus-csv":
        sections = nexus_sections(path)
    elif fmt == "c3d":
        sections = [s for s, v in (("points", cap.markers), ("analogs", cap.analogs)) if v is not None]
    else:
        sections = ["samples"]
        out["truncated_lines"] = cap.metadata.get("truncated_lines", 0)
        out["missing_seq"] = cap.metadata.get("missing_seq", 0)
    out["sections"] = sections
    out.update(summarize_capture(cap))
    return out
