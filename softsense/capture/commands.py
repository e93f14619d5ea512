"""``softsense inspect FILE... [--json]``: describe capture files and datasets."""

from __future__ import annotations

import argparse
import json
import sys

from softsense.capture.summary import summarize

__all__ = ["configure_inspect", "run_inspect"]


def configure_inspect(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="Nexus CSV, C3D, softsense sensor log or HDF5 dataset")
    parser.add_argument("--json", action="store_true", help='print {"files": [summary, ...]} as JSON')


def _names(names: list[str], limit: int = 12) -> str:
    return ", ".join(names[:limit]) + (f", ... (+{len(names) - limit})" if len(names) > limit else "")


def _span(span: list[float] | None) -> str:
    return "-" if span is None else f"{span[0]:.4f} .. {span[1]:.4f} s"


def _table(s: dict):
    from rich.table import Table

    t = Table(title=f"{s['path']}  [{s['format']}]", show_header=True, title_justify="left")
    t.add_column("item")
    t.add_column("value", overflow="fold")
    t.add_row("sections", ", ".join(s.get("sections", [])))
    if s["format"] == "hdf5-dataset":
        t.add_row("robot / target", f"{s['robot']} / {s['target_type']} grid {s['grid']}")
        t.add_row("window", f"{s['window']} samples at {s['sensor_rate_hz']:g} Hz (markers {s['marker_rate_hz']:g} Hz)")
        t.add_row("channels", f"{len(s['channels'])}: {_names(s['channels'])}")
        t.add_row("episodes", json.dumps(s["episodes"]))
        t.add_row("windows", json.dumps(s["windows"]))
        return t
    m, a = s.get("markers"), s.get("analogs")
    if m:
        t.add_row("markers", f"{m['count']} at {m['rate_hz']:g} Hz, {m['frames']} frames, first frame {m['first_frame']}")
        t.add_row("marker names", _names(m["names"]))
        t.add_row("marker gaps", f"{m['gaps']} missing samples on {m['rows_with_gaps']} frames")
        t.add_row("marker time", _span(m["time_span_s"]))
    if a:
        t.add_row("analogs", f"{a['channel_count']} channels at {a['rate_hz']:g} Hz, {a['samples']} samples")
        t.add_row("devices", _names(a["devices"], 6))
        t.add_row("channels", _names(a["labels"]))
        t.add_row("units", ", ".join(a["units"]))
        t.add_row("analog time", _span(a["time_span_s"]))
    if "truncated_lines" in s:
        t.add_row("log", f"{s['truncated_lines']} truncated line(s), {s['missing_seq']} missing sample(s) by seq")
    return t


def run_inspect(args: argparse.Namespace) -> int:
    summaries = [summarize(f) for f in args.files]
    if args.json:
        sys.stdout.write(json.dumps({"files": summaries}, indent=2) + "\n")
        return 0
    from rich.console import Console

    console = Console()
    for s in summaries:
        console.print(_table(s))
    return 0
