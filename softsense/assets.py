"""Robot and sensor-layout assets (TOML files under ``assets/``).

The asset folder is ``assets/`` at the repository root (an editable install, as the
Makefile makes, finds it there) or the folder named by the environment variable
``SOFTSENSE_ASSETS``. A robot is named by its file stem (``joint``, ``membrane``) or by a
path to a TOML file of the same form.

Dimensions in asset files are in millimetres (a file boundary); everything returned here is
in SI units (metres).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from softsense.errors import ConfigError

__all__ = ["assets_dir", "asset_path", "robot_path", "load_robot_toml", "MarkerLayout", "marker_layout", "ROBOTS"]

ROBOTS = ("joint", "membrane")


def assets_dir() -> Path:
    """The folder holding ``robots/`` and ``layouts/``."""
    env = os.environ.get("SOFTSENSE_ASSETS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "assets"


def asset_path(name: str | Path, folder: str, what: str) -> Path:
    """Path of an asset TOML from a name (``joint``: ``assets/<folder>/joint.toml``) or a path.

    ``what`` names the kind in error messages (``"robot"``, ``"sensor layout"``).
    """
    p = Path(name)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"{what} file {p} does not exist")
        return p
    cand = assets_dir() / folder / f"{name}.toml"
    if not cand.is_file():
        known = sorted(q.stem for q in (assets_dir() / folder).glob("*.toml"))
        raise ConfigError(f"unknown {what} {name!r}; known: {known}")
    return cand


def robot_path(robot: str | Path) -> Path:
    """Path of a robot's TOML file, from a name (``joint``) or a path."""
    return asset_path(robot, "robots", "robot")


def load_robot_toml(robot: str | Path) -> dict[str, Any]:
    """The robot's TOML as a dict (units as written in the file: mm, kPa ... per key name)."""
    path = robot_path(robot)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


class MarkerLayout(NamedTuple):
    """Where a robot's motion-capture markers are and what they are for.

    Attributes
    ----------
    robot : ``"joint"`` or ``"membrane"`` (the target type)
    subject : Vicon subject name; full marker names are ``subject:marker``
    names : all marker names (without subject), in layout order
    nominal : (M, 3) float64, metres, robot frame, the unloaded/flat position of each marker
    groups : role -> marker names. joint: ``bottom``, ``top``; membrane: ``grid``, ``frame``
    frame_y_marker : joint only: the bottom marker the robot frame's y axis points to
    grid_shape : membrane only: (rows, cols) of the marker grid, else (0, 0)
    surface_extent : membrane only: (x0, x1, y0, y1) metres, robot frame: the Bézier patch
        domain (u = (x - x0) / (x1 - x0), v = (y - y0) / (y1 - y0)); else zeros
    """

    robot: str
    subject: str
    names: tuple[str, ...]
    nominal: np.ndarray
    groups: dict[str, tuple[str, ...]]
    frame_y_marker: str
    grid_shape: tuple[int, int]
    surface_extent: tuple[float, float, float, float]

    def full_names(self, group: str | None = None) -> tuple[str, ...]:
        """``subject:marker`` names of a group (or of all markers)."""
        names = self.names if group is None else self.groups[group]
        return tuple(f"{self.subject}:{n}" for n in names)

    def nominal_of(self, group: str) -> np.ndarray:
        """(K, 3) float64, metres, robot frame: nominal positions of a group's markers."""
        idx = [self.names.index(n) for n in self.groups[group]]
        return self.nominal[idx]


def marker_layout(robot: str | Path | dict[str, Any]) -> MarkerLayout:
    """The marker layout of a robot (name, TOML path, or an already-loaded TOML dict)."""
    spec = robot if isinstance(robot, dict) else load_robot_toml(robot)
    try:
        kind = spec["robot"]["kind"]
        mk = spec["markers"]
        subject = mk["subject"]
    except KeyError as exc:
        raise ConfigError(f"robot spec lacks {exc}") from exc
    mm = 1e-3
    if kind == "joint":
        bottom = tuple(mk["bottom"])
        top = tuple(mk["top"])
        names = bottom + top
        rb = float(mk["bottom_radius_mm"]) * mm
        rt = float(mk["top_radius_mm"]) * mm
        h = float(mk["rest_height_mm"]) * mm
        ang = np.deg2rad(90.0 + np.array([0.0, 120.0, 240.0]))
        pb = np.stack([rb * np.cos(ang), rb * np.sin(ang), np.zeros(3)], axis=1)
        pt = np.stack([rt * np.cos(ang), rt * np.sin(ang), np.full(3, h)], axis=1)
        nominal = np.concatenate([pb, pt])
        groups = {"bottom": bottom, "top": top}
        return MarkerLayout("joint", subject, names, nominal, groups, str(mk.get("frame_y_marker", bottom[0])),
                            (0, 0), (0.0, 0.0, 0.0, 0.0))
    if kind == "membrane":
        rows, cols = (int(x) for x in mk["grid"])
        pitch = float(mk["pitch_mm"]) * mm
        prefix = mk.get("grid_prefix", "G")
        xs = (np.arange(cols) - (cols - 1) / 2) * pitch
        ys = (np.arange(rows) - (rows - 1) / 2) * pitch
        grid_names, grid_pos = [], []
        for r in range(rows):
            for c in range(cols):
                grid_names.append(f"{prefix}{r + 1}{c + 1}")
                grid_pos.append((xs[c], ys[r], 0.0))
        frame = tuple(mk["frame"])
        half = float(mk["frame_half_width_mm"]) * mm
        fz = float(mk.get("frame_z_mm", 0.0)) * mm
        corners = [(-half, -half, fz), (half, -half, fz), (half, half, fz), (-half, half, fz)]
        if len(frame) != 4:
            raise ConfigError("membrane frame needs 4 markers (corners, counter-clockwise from -x,-y)")
        names = tuple(grid_names) + frame
        nominal = np.array(grid_pos + corners, dtype=np.float64)
        ext = mk.get("surface_extent_mm")
        if ext is None:
            ext = [xs[0] / mm, xs[-1] / mm, ys[0] / mm, ys[-1] / mm]
        extent = tuple(float(e) * mm for e in ext)
        groups = {"grid": tuple(grid_names), "frame": frame}
        return MarkerLayout("membrane", subject, names, nominal, groups, "", (rows, cols), extent)  # type: ignore[arg-type]
    raise ConfigError(f"unknown robot kind {kind!r} (expected 'joint' or 'membrane')")
