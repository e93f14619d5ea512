"""Domain randomisation: per-episode config overrides drawn from documented ranges.

The ranges are data, one TOML file per robot (``assets/randomize/<robot>.toml``, or any file
given to ``softsense simulate ROBOT --randomize FILE``) with one ``[randomize]`` table whose keys
are paths of the merged robot config (``robot.mechanics.cable_length_mm``,
``sensors.ldr.r10_kohm``, ``episode.sensor_build_seed``) and whose values are

``{ low = a, high = b }``
    an absolute value drawn uniformly in ``[a, b]``;
``{ scale = [a, b] }``
    a factor on the current (nominal) value drawn log-uniformly in ``[a, b]`` (so ``[0.5, 2]``
    is symmetric about 1);
``integer = true``
    with ``low``/``high``: an integer drawn uniformly in ``[low, high]``.
``bounds = [lo, hi]``
    optional physical limits of an absolute range: a widened range (the range-width study,
    :meth:`Randomization.widened`) is clipped to them (a jitter amplitude cannot be negative,
    nor so large that a sensor sinks into its mount).

An optional ``[follow]`` table couples a config value to drawn factors instead of drawing it:
``"robot.actuation.pressure_max_kPa" = ["robot.material.c10_kPa", "robot.sheet.lid_thickness_mm"]``
multiplies the value at the key by the product of the factors drawn for the listed
``scale`` ranges (e.g. a second build of a membrane is driven to the same deflections, not to
the same pressures: the pressure at a given stretch of a thin hyperelastic sheet is
proportional to modulus x thickness). A followed key must be a number and every listed key a
``scale`` range of the same file.

The value at a path may be a number, a list of numbers (``scale`` only: every element is
scaled) or a sensor-parameter table ``{nominal, range}``: then the nominal is set (``low/high``)
or scaled (``scale``) and its per-unit ``range`` moved with it (shifted by the same amount, or
scaled by the same factor), so that the per-unit spread that
:func:`softsense.optics.layout.randomize_layout` draws stays around the new nominal.

Why separate files rather than a ``[randomize]`` table inside each robot TOML: the robot TOML
is the description of one build and every key in it is a config key that ``--set`` may
override and every kind validates; the ranges describe what *other* builds may look like, are
read only by the randomiser, and a user with their own robot TOML points ``--randomize`` at
their own file (docs/transfer.md).

Determinism: the draws of episode ``e`` of a run with seed ``s`` and sequence ``q`` come from
``numpy.random.default_rng(SeedSequence([s, e, q, RANDOMIZE_STREAM]))``: independent of the
number of workers and of the episode's own actuation/noise streams
(:func:`softsense.synth.episode.episode_seed`). Each capture's metadata records the ranges,
their source and the drawn values (``metadata["randomization"]``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from softsense.errors import ConfigError

__all__ = ["RANDOMIZE_STREAM", "ParamRange", "Randomization", "load_randomization", "randomization_seed",
           "episode_config"]

#: fourth entry of the randomisation's seed sequence (keeps it apart from the episode streams)
RANDOMIZE_STREAM = 0x52414E44

_SEQUENCES = ("train", "test")


@dataclass(frozen=True)
class ParamRange:
    """One randomised config path.

    key : dotted config path; mode : ``"abs"`` (value in [low, high]) or ``"scale"`` (factor in
    [low, high], log-uniform); integer : draw an integer (``abs`` only)
    """

    key: str
    mode: str
    low: float
    high: float
    integer: bool = False
    bounds: tuple[float, float] | None = None

    def value_at(self, u: float) -> float:
        """The drawn quantity (value or factor) at quantile ``u`` in [0, 1]."""
        u = min(max(float(u), 0.0), 1.0)
        if self.mode == "scale":
            return float(math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low))))
        if self.integer:
            return float(min(int(self.high), int(math.floor(self.low + u * (self.high - self.low + 1)))))
        return float(self.low + u * (self.high - self.low))

    def widened(self, factor: float) -> "ParamRange":
        """The range with its half-width multiplied by ``factor`` about its centre (log centre
        for ``scale``); integer ranges (seeds) are unchanged."""
        if self.integer or factor == 1.0:
            return self
        if self.mode == "scale":
            c, h = 0.5 * (math.log(self.low) + math.log(self.high)), 0.5 * (math.log(self.high) - math.log(self.low))
            return replace(self, low=math.exp(c - factor * h), high=math.exp(c + factor * h))
        c, h = 0.5 * (self.low + self.high), 0.5 * (self.high - self.low)
        lo, hi = c - factor * h, c + factor * h
        if self.bounds is not None:
            lo, hi = max(lo, self.bounds[0]), min(hi, self.bounds[1])
        return replace(self, low=lo, high=hi)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"key": self.key, "mode": self.mode, "low": self.low, "high": self.high}
        if self.integer:
            d["integer"] = True
        if self.bounds is not None:
            d["bounds"] = list(self.bounds)
        return d


@dataclass(frozen=True)
class Randomization:
    """The ranges of one robot (see the module doc). ``source`` : the file they came from;
    ``width`` : the factor applied to every half-width (1 = as documented)."""

    ranges: tuple[ParamRange, ...]
    source: str = ""
    width: float = 1.0
    #: ((followed key, (keys of scale ranges whose drawn factors multiply it)), ...)
    follow: tuple[tuple[str, tuple[str, ...]], ...] = ()

    def widened(self, factor: float) -> "Randomization":
        """Every range's half-width times ``factor`` (the range-width study)."""
        if not factor > 0:
            raise ConfigError(f"a randomisation width factor must be positive, got {factor}")
        return Randomization(tuple(r.widened(factor) for r in self.ranges), self.source, self.width * factor,
                             self.follow)

    def draw_quantiles(self, seed: int, episode: int, sequence: str = "train") -> np.ndarray:
        """(P,) float64 quantiles in [0, 1), one per range, of episode ``episode`` of a run."""
        rng = np.random.default_rng(randomization_seed(seed, episode, sequence))
        return rng.random(len(self.ranges))

    def overrides(self, config: Mapping[str, Any], quantiles: Sequence[float]) -> tuple[dict, dict]:
        """Config overrides at the given quantiles ((P,) in [0, 1]) and the record of what was drawn.

        ``config`` : the merged config tree (file units) the factors apply to.
        Returns ``(overrides tree, {key: {"u": quantile, "drawn": value or factor, "value": new
        config value}})``.
        """
        q = np.asarray(quantiles, dtype=np.float64).reshape(-1)
        if q.size != len(self.ranges):
            raise ConfigError(f"{len(self.ranges)} quantiles needed, got {q.size}")
        tree: dict[str, Any] = {}
        drawn: dict[str, Any] = {}
        for r, u in zip(self.ranges, q):
            cur = _get(config, r.key, self.source)
            d = r.value_at(u)
            new = _apply_one(cur, r, d, self.source)
            _set(tree, r.key, new)
            drawn[r.key] = {"u": float(u), "drawn": int(d) if r.integer else d, "value": copy.deepcopy(new)}
        for key, srcs in self.follow:
            cur = _get(config, key, self.source)
            if isinstance(cur, bool) or not isinstance(cur, (int, float)):
                raise ConfigError(f"{self.source}: [follow] {key!r} must be a number, got {cur!r}")
            f = float(np.prod([float(drawn[k]["drawn"]) for k in srcs]))
            _set(tree, key, float(cur) * f)
            drawn[key] = {"follows": list(srcs), "drawn": f, "value": float(cur) * f}
        return tree, drawn

    def record(self, drawn: Mapping[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
        """What a capture's ``metadata["randomization"]`` holds: source, width, ranges, draw."""
        out: dict[str, Any] = {"source": self.source, "width": self.width,
                               "ranges": [r.to_dict() for r in self.ranges]}
        if self.follow:
            out["follow"] = {k: list(v) for k, v in self.follow}
        if drawn is not None:
            out["drawn"] = dict(drawn)
        out.update(extra)
        return out


def randomization_seed(seed: int, episode: int, sequence: str = "train") -> np.random.SeedSequence:
    """Seed sequence of one episode's randomisation (independent of workers and of
    :func:`softsense.synth.episode.episode_seed`'s streams)."""
    if sequence not in _SEQUENCES:
        raise ConfigError(f"unknown sequence {sequence!r}; expected one of {_SEQUENCES}")
    return np.random.SeedSequence([int(seed), int(episode), _SEQUENCES.index(sequence), RANDOMIZE_STREAM])


def _get(tree: Mapping[str, Any], key: str, where: str) -> Any:
    node: Any = tree
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{where}: randomised key {key!r} is not in the robot config")
        node = node[part]
    return node


def _set(tree: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = tree
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


def _apply_one(cur: Any, r: ParamRange, d: float, where: str) -> Any:
    """The new config value of ``r.key`` (current value ``cur``) for the drawn ``d``."""
    if isinstance(cur, bool):
        raise ConfigError(f"{where}: {r.key!r} is a boolean and cannot be randomised")
    if isinstance(cur, Mapping):
        if "nominal" not in cur:
            raise ConfigError(f"{where}: {r.key!r} is a table without a nominal value")
        nom = float(cur["nominal"])
        out = dict(cur)
        if r.mode == "scale":
            out["nominal"] = nom * d
            if "range" in cur:
                out["range"] = [float(x) * d for x in cur["range"]]
        else:
            out["nominal"] = d
            if "range" in cur:
                out["range"] = [float(x) + (d - nom) for x in cur["range"]]
        return out
    if isinstance(cur, list):
        if r.mode != "scale" or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in cur):
            raise ConfigError(f"{where}: {r.key!r} is a list: only {{scale = [lo, hi]}} of numbers applies")
        return [float(x) * d for x in cur]
    if isinstance(cur, (int, float)):
        if r.mode == "scale":
            return float(cur) * d
        return int(d) if r.integer else float(d)
    raise ConfigError(f"{where}: {r.key!r} is {type(cur).__name__} {cur!r}, not a number, list or "
                      "{nominal, range} table")


def _parse_entry(key: str, spec: Any, where: str) -> ParamRange:
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: [randomize] {key!r} must be a table {{low, high}} or {{scale = [lo, hi]}}")
    unknown = set(spec) - {"low", "high", "scale", "integer", "bounds"}
    if unknown:
        raise ConfigError(f"{where}: [randomize] {key!r} has unknown fields {sorted(unknown)} "
                          "(expected low/high, scale, integer)")
    integer = bool(spec.get("integer", False))
    if "scale" in spec:
        if "low" in spec or "high" in spec or integer or "bounds" in spec:
            raise ConfigError(f"{where}: [randomize] {key!r}: give either scale or low/high")
        s = spec["scale"]
        if not (isinstance(s, list) and len(s) == 2 and all(isinstance(v, (int, float)) for v in s)
                and 0 < float(s[0]) <= float(s[1])):
            raise ConfigError(f"{where}: [randomize] {key!r}: scale must be [lo, hi] with 0 < lo <= hi, got {s!r}")
        return ParamRange(key, "scale", float(s[0]), float(s[1]))
    if "low" not in spec or "high" not in spec:
        raise ConfigError(f"{where}: [randomize] {key!r} needs low and high (or scale)")
    lo, hi = spec["low"], spec["high"]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) or float(lo) > float(hi):
        raise ConfigError(f"{where}: [randomize] {key!r}: need numbers low <= high, got {lo!r}, {hi!r}")
    bounds = spec.get("bounds")
    if bounds is not None:
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(isinstance(v, (int, float)) for v in bounds)
                and float(bounds[0]) <= float(lo) and float(hi) <= float(bounds[1])):
            raise ConfigError(f"{where}: [randomize] {key!r}: bounds must be [lo, hi] around [low, high], "
                              f"got {bounds!r}")
        bounds = (float(bounds[0]), float(bounds[1]))
    return ParamRange(key, "abs", float(lo), float(hi), integer, bounds)


def _parse_follow(table: Any, ranges: Sequence[ParamRange], where: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    if table is None:
        return ()
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: [follow] must be a table of key = [scale range keys]")
    modes = {r.key: r.mode for r in ranges}
    out = []
    for key, srcs in table.items():
        if key in modes:
            raise ConfigError(f"{where}: [follow] {key!r} is also a randomised range")
        if not (isinstance(srcs, list) and srcs and all(isinstance(k, str) for k in srcs)):
            raise ConfigError(f"{where}: [follow] {key!r} must be a non-empty list of range keys, got {srcs!r}")
        for k in srcs:
            if modes.get(k) != "scale":
                raise ConfigError(f"{where}: [follow] {key!r}: {k!r} is not a {{scale = [lo, hi]}} range of this file")
        out.append((str(key), tuple(srcs)))
    return tuple(out)


def load_randomization(robot: Any, path: str | Path | None = None, *, width: float = 1.0) -> Randomization:
    """The ranges of a robot: ``path`` (a TOML file with a ``[randomize]`` table) or, by
    default, ``assets/randomize/<robot stem>.toml``. Every key is checked against the robot's
    merged config (a :class:`softsense.robots.Robot` or a robot name): an unknown path, a
    boolean or a string value, or a range whose centre or low / high corner is not a valid
    build (e.g. a negative stiffness) is a ConfigError before any work."""
    from softsense.robots import Robot, load_robot
    from softsense.robots.assets import asset_path, read_toml

    rb = robot if isinstance(robot, Robot) else load_robot(robot)
    if path is None:
        stem = Path(str(rb.config.get("robot_file") or rb.name)).stem
        p = asset_path(stem, "randomize", "randomisation ranges")
    else:
        p = asset_path(str(path), "randomize", "randomisation ranges")
    data = read_toml(p, "randomisation ranges")
    table = data.get("randomize")
    if not isinstance(table, Mapping) or not table:
        raise ConfigError(f"{p}: needs a non-empty [randomize] table")
    ranges = tuple(_parse_entry(str(k), v, str(p)) for k, v in table.items())
    rnd = Randomization(ranges, str(p), follow=_parse_follow(data.get("follow"), ranges, str(p)))
    if width != 1.0:
        rnd = rnd.widened(width)
    # every key resolves and the centre and the corners of the box are valid builds, before any work
    for u in (0.5, 0.0, 1.0):
        tree, _ = rnd.overrides(rb.config, np.full(len(rnd.ranges), u))
        load_robot(rb, tree)
    return rnd


def episode_config(config: Mapping[str, Any], rnd: Randomization, seed: int, episode: int,
                   sequence: str = "train", *, quantiles: Sequence[float] | None = None
                   ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The merged config of one randomised episode and its metadata record.

    config : the merged, validated tree of the run (``Robot.config``); quantiles : (P,) to use
    instead of the seeded draw (e.g. a fixed "reality" near the range edges).
    Returns ``(config tree for simulate_episode(config=...), record)``; the new tree is
    validated (ConfigError if a draw gives an invalid build).
    """
    from softsense.robots import load_robot, robot_from_config

    q = rnd.draw_quantiles(seed, episode, sequence) if quantiles is None else np.asarray(quantiles, np.float64)
    tree, drawn = rnd.overrides(config, q)
    rb = load_robot(robot_from_config(config), tree)
    return dict(rb.config), rnd.record(drawn, seed=int(seed), episode=int(episode), sequence=sequence)
