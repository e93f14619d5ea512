"""Read or write any capture file, choosing the format by content (reading) or suffix (writing).

Sniffing: a sensor log by its first line (``# softsense-sensorlog 1``), a C3D by its header
byte, a Nexus CSV by a ``Devices`` / ``Trajectories`` title line (blank lines may precede it).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from softsense.capture.c3d import is_c3d, read_c3d, write_c3d
from softsense.capture.nexus import SECTION_TITLES, read_nexus, write_nexus
from softsense.capture.sensorlog import is_sensor_log, read_sensor_log
from softsense.capture.types import Capture
from softsense.errors import FormatError

__all__ = ["sniff_format", "read_capture", "write_capture", "FORMATS"]

FORMATS = ("nexus-csv", "c3d", "sensorlog", "hdf5-dataset")
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _looks_nexus(path: Path, max_lines: int = 200) -> bool:
    try:
        with open(path, "rb") as fh:
            for _ in range(max_lines):
                raw = fh.readline(4096)
                if not raw:
                    return False
                line = raw.decode("latin-1").strip().rstrip(",").strip()
                if line in SECTION_TITLES:
                    return True
                if line:
                    return False
    except OSError:
        return False
    return False


def sniff_format(path: str | Path) -> str:
    """The format of a file: one of :data:`FORMATS`; :class:`FormatError` if none fits."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "no such file")
    if is_sensor_log(path):
        return "sensorlog"
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head == _HDF5_MAGIC:
        return "hdf5-dataset"
    if path.suffix.lower() == ".c3d" or (is_c3d(path) and not _looks_nexus(path)):
        if is_c3d(path):
            return "c3d"
    if _looks_nexus(path):
        return "nexus-csv"
    raise FormatError(path, "unknown capture format",
                      expected="a Nexus CSV (a 'Trajectories' or 'Devices' title line), a C3D file, "
                               "a softsense sensor log or a softsense HDF5 dataset")


def read_capture(path: str | Path | Sequence[str | Path]) -> Capture:
    """Read a capture from one file, or from two Nexus CSVs (markers + devices) merged.

    Returns the :class:`Capture` (markers in metres, analogs in file units).
    """
    if not isinstance(path, (str, Path)):
        paths = [Path(p) for p in path]
        if len(paths) == 1:
            return read_capture(paths[0])
        if len(paths) != 2:
            raise ValueError("read_capture takes one path or two (markers + devices)")
        for p in paths:
            if sniff_format(p) != "nexus-csv":
                raise FormatError(p, "only Nexus CSV files can be merged", expected="a Nexus CSV")
        return read_nexus(paths)
    fmt = sniff_format(path)
    if fmt == "nexus-csv":
        return read_nexus(path)
    if fmt == "c3d":
        return read_c3d(path)
    if fmt == "sensorlog":
        return read_sensor_log(path).capture
    raise FormatError(path, "an HDF5 dataset is not a capture", expected="a Nexus CSV, C3D or sensor log")


def write_capture(capture: Capture, path: str | Path, format: str | None = None) -> list[Path]:
    """Write a capture: ``.csv`` -> Nexus CSV (+ sidecar), ``.c3d`` -> C3D. Returns paths written."""
    path = Path(path)
    fmt = format or {".csv": "nexus-csv", ".c3d": "c3d"}.get(path.suffix.lower())
    if fmt == "nexus-csv":
        return write_nexus(capture, path)
    if fmt == "c3d":
        return [write_c3d(capture, path)]
    raise ValueError(f"cannot choose a format for {path.name!r} (use .csv or .c3d, or format='nexus-csv'|'c3d')")
