"""Captures: the Capture type, Vicon Nexus CSV, C3D, softsense sensor logs, HDF5 datasets.

A leaf subpackage: imports only ``softsense.errors``, ``softsense._io`` and
``softsense.provenance``.
"""

from softsense.capture.c3d import read_c3d, write_c3d
from softsense.capture.dataset import (
    Dataset,
    DatasetInfo,
    Episode,
    SplitArrays,
    read_dataset,
    write_dataset,
)
from softsense.capture.io import read_capture, sniff_format, write_capture
from softsense.capture.nexus import read_nexus, sidecar_path, write_nexus
from softsense.capture.sensorlog import SensorLog, SensorLogWriter, read_sensor_log
from softsense.capture.summary import summarize
from softsense.capture.types import (
    ACTUATION_DEVICE,
    LOAD_DEVICE,
    SENSOR_DEVICE,
    Analogs,
    Capture,
    Markers,
)
from softsense.capture.windows import Windows, sensor_windows

__all__ = [
    "Markers", "Analogs", "Capture", "SENSOR_DEVICE", "ACTUATION_DEVICE", "LOAD_DEVICE",
    "read_nexus", "write_nexus", "sidecar_path",
    "read_c3d", "write_c3d",
    "SensorLogWriter", "SensorLog", "read_sensor_log",
    "DatasetInfo", "Episode", "Dataset", "SplitArrays", "write_dataset", "read_dataset",
    "Windows", "sensor_windows",
    "read_capture", "write_capture", "sniff_format",
    "summarize",
]
