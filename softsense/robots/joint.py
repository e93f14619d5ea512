"""The soft continuum joint (paper: "Soft continuum joint"): three bellows between a fixed bottom
frame and a moving top frame, a central cable, a gripper with a payload on top.

Kind ``joint``; target type ``rigid`` (R, T of the top marker triangle relative to the bottom
one). Mechanics: the reduced 6-DOF model (:mod:`softsense.sim.joint`); chamber surfaces for the
optics from the reduced sweep or, with ``episode.joint_mesh = "shell"``, from the thin-shell
bellows (:mod:`softsense.sim.bellows_hifi`); optics lookup tables (:mod:`softsense.synth.tables`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from softsense.errors import ConfigError
from softsense.robots.base import Robot, RobotKind, register_kind
from softsense.shape.layout import MarkerLayout

__all__ = ["JointKind", "JointSim", "joint_marker_layout", "load_joint"]

_MM = 1e-3


def joint_marker_layout(spec: Mapping[str, Any], where: str = "joint") -> MarkerLayout:
    """Three markers on the bottom triangle, three on the top one, at 90, 210, 330 degrees."""
    try:
        mk = spec["markers"]
        subject = mk["subject"]
        bottom = tuple(mk["bottom"])
        top = tuple(mk["top"])
        rb = float(mk["bottom_radius_mm"]) * _MM
        rt = float(mk["top_radius_mm"]) * _MM
        h = float(mk["rest_height_mm"]) * _MM
    except KeyError as exc:
        raise ConfigError(f"{where}: [markers] lacks {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: [markers]: {exc}") from None
    if len(bottom) != 3 or len(top) != 3 or len(set(bottom + top)) != 6:
        raise ConfigError(f"{where}: the joint needs 3 distinct bottom and 3 distinct top markers")
    ang = np.deg2rad(90.0 + np.array([0.0, 120.0, 240.0]))
    pb = np.stack([rb * np.cos(ang), rb * np.sin(ang), np.zeros(3)], axis=1)
    pt = np.stack([rt * np.cos(ang), rt * np.sin(ang), np.full(3, h)], axis=1)
    fy = str(mk.get("frame_y_marker", bottom[0]))
    if fy not in bottom:
        raise ConfigError(f"{where}: markers.frame_y_marker {fy!r} is not a bottom marker {bottom}")
    return MarkerLayout("joint", subject, bottom + top, np.concatenate([pb, pt]), {"bottom": bottom, "top": top},
                        fy, (0, 0), (0.0, 0.0, 0.0, 0.0), "rigid")


#: bounds of plausibility for a tabletop soft robot, by the unit its key names (a value outside
#: is a typo or a unit mistake, refused before any work): lengths up to 10 m, masses up to
#: 100 kg, pressures up to 10 MPa
_PLAUSIBLE = {"_mm": 1e4, "_g": 1e5, "_kPa": 1e4}


def _check_plausible(table: Mapping[str, Any], path: str, where: str) -> None:
    for k, v in table.items():
        if isinstance(v, Mapping):
            _check_plausible(v, f"{path}.{k}", where)
            continue
        for suffix, bound in _PLAUSIBLE.items():
            if not k.endswith(suffix) or "_per_" in k:  # a length, not a stiffness per mm
                continue
            vals = v if isinstance(v, list) else [v]
            for x in vals:
                if isinstance(x, (int, float)) and not isinstance(x, bool) and not (np.isfinite(x) and abs(x) <= bound):
                    raise ConfigError(f"{where}: {path}.{k} = {x!r} is not plausible (expected a finite value of "
                                      f"at most {bound:g} {suffix[1:]})")


class JointSim:
    """The reduced joint; ``mesh_mode`` "reduced" sweeps the bellows meshes from the reduced state,
    "shell" solves the shell bellows (softsense.sim.bellows_hifi) in ``step`` so that ``meshes()``
    stays cheap; a frame whose shell solve did not converge is not converged."""

    n_chambers = 3

    def __init__(self, model: Any, mesh_mode: str = "reduced"):
        from softsense.sim import joint as J
        from softsense.sim.joint import joint_chamber_meshes

        self._J, self._meshes = J, joint_chamber_meshes
        self.model = model
        self.state = J.joint_rest_state(model)
        self.mesh_mode = mesh_mode
        self.shell_failures = 0  # frames whose shell solve did not converge
        if mesh_mode == "shell":
            from softsense.sim import bellows_hifi as BH
            from softsense.sim.shell import SolverCache

            self._BH = BH
            self.hifi = BH.make_shell_bellows(model)
            self.hifi_state = BH.shell_bellows_rest_state(self.hifi)
            self._caches = [SolverCache() for _ in range(3)]
            # the rest meshes (the optics' topology and rest frame) from the same mode
            if not self._solve_shell(np.zeros(3)):
                raise RuntimeError("shell bellows did not converge at the joint's rest state (a model error)")
            self.shell_failures = 0
        elif mesh_mode != "reduced":
            raise ConfigError(f"joint mesh mode must be 'reduced' or 'shell', got {mesh_mode!r}")

    def _solve_shell(self, pressures: np.ndarray) -> bool:
        meshes, self.hifi_state, ok = self._BH.shell_chamber_meshes(
            self.hifi, self.hifi_state, self.model, self.state, pressures, caches=self._caches)
        self._shell_meshes = meshes
        if not ok.all():
            self.shell_failures += 1
        return bool(ok.all())

    def step(self, pressures: np.ndarray, payload: float, force: np.ndarray, force_point: np.ndarray,
             dt: float = 0.0) -> bool:
        res = self._J.step(self.model, self.state, self._J.JointInputs(pressures, payload, force, force_point),
                           dt=dt)
        if res.converged:
            self.state = res.state
            if self.mesh_mode == "shell":  # the previous shapes stay where the reduced step failed
                return self._solve_shell(np.asarray(pressures, dtype=np.float64))
        return bool(res.converged)

    def step_frames(self, pressures: np.ndarray, payload: np.ndarray, force: np.ndarray, force_point: np.ndarray,
                    dts: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """K calls of :meth:`step` (then :meth:`markers` and the optics table row) in a row.

        pressures : (K, 3) Pa; payload : (K,) kg; force : (K, 3) N; force_point : (3,) m; dts : (K,) s.
        Returns converged (K,) bool, markers (K, 6, 3) m robot frame, and the table rows: bellows
        twists (K, 3, 6) and top-frame poses (K, 4, 4) (``softsense.synth.tables.table_row``),
        each as it would be read after that frame's ``step``. The reduced meshes run the frames
        in one compiled loop (:func:`softsense.sim.joint.step_frames`); the shell meshes frame by frame.
        """
        J = self._J
        if self.mesh_mode == "shell":
            K = len(pressures)
            ok = np.zeros(K, dtype=bool)
            q, R = np.empty((K, 6)), np.empty((K, 3, 3))
            for j in range(K):
                ok[j] = self.step(pressures[j], float(payload[j]), force[j], force_point, float(dts[j]))
                q[j], R[j] = self.state.q, self.state.R
        else:
            run = J.step_frames(self.model, self.state, pressures, payload, force, force_point, dts)
            self.state = run.state
            ok, q, R = run.converged, run.q, run.R
        return ok, J.joint_marker_positions_batch(self.model, q, R), (J.bellows_twists_batch(self.model, q),
                                                                      _poses(q, R))

    def markers(self) -> np.ndarray:
        return self._J.joint_marker_positions(self.model, self.state)

    def meshes(self) -> list:
        if self.mesh_mode == "shell":
            return list(self._shell_meshes)
        return self._meshes(self.model, self.state)

    def poses(self) -> dict[str, np.ndarray]:
        T = np.eye(4)
        T[:3, :3] = self.state.R
        T[:3, 3] = self.state.p
        return {"top": T}


def _poses(q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(K, 4, 4) top-frame poses from q (K, 6) and R (K, 3, 3) (as :meth:`JointSim.poses`)."""
    T = np.zeros((len(q), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = q[:, 3:6]
    T[:, 3, 3] = 1.0
    return T


@register_kind
class JointKind(RobotKind):
    name = "joint"
    target_type = "rigid"
    default_mechanics_rate_hz = 100.0
    carries_payload = True
    has_optics_tables = True
    calibratable = True
    episode_defaults = {
        # where the bellows' inner surfaces (what the optics sees) come from. "reduced": the
        # corrugated profile swept along each bellows' uniform-strain curve (cheap, the default);
        # "shell": high fidelity, the thin-shell bellows of [calibration.shell] solved every
        # mechanics frame with its cap pose prescribed by the reduced state (~0.14 x real time,
        # bench/joint_hifi.py; the markers are unchanged; optics "table" is refused, its tables
        # are built from reduced meshes, so "auto" means "direct")
        "joint_mesh": "reduced",
    }
    #: study transfer's default "reality": a second build (see softsense.learn.studies)
    reality_gap = {
        "episode": {"sensor_build_seed": 7},
        "robot": {"mechanics": {"laws": {"axial_stiffness_N_per_mm": 2.4, "bending_stiffness_Nmm_per_deg": 1.2}}},
        "sensors": {"led": {"intensity_cd": {"nominal": 0.36, "range": [0.27, 0.45]}}},
    }
    demo = {"train_episodes": 4, "train_duration_s": 45.0, "test_duration_s": 30.0, "epochs": 60}

    def marker_layout(self, spec: Mapping[str, Any], where: str) -> MarkerLayout:
        return joint_marker_layout(spec, where)

    def build_mechanics(self, spec: Mapping[str, Any], layout: MarkerLayout, *, where: str,
                        base_dir: Path | None) -> Any:
        from softsense.sim.joint import joint_model

        _check_plausible(spec.get("mechanics", {}), "mechanics", where)
        return joint_model(spec, layout, where=where)

    def n_chambers(self, mechanics: Any) -> int:
        return 3

    def validate_episode(self, mechanics: Any, episode: Mapping[str, Any]) -> None:
        mesh = episode.get("joint_mesh", "reduced")
        if mesh not in ("reduced", "shell"):
            raise ConfigError(f"episode.joint_mesh must be 'reduced' or 'shell', got {mesh!r}")
        if mesh == "shell":
            if episode["optics_mode"] == "table":
                raise ConfigError("episode.optics_mode = 'table' needs episode.joint_mesh = 'reduced' (the tables are "
                                  "built from the reduced meshes); use 'direct' or 'auto' with the shell meshes")
            from softsense.sim.bellows_hifi import shell_settings

            shell_settings(mechanics)  # validates [calibration.shell] before any work

    def auto_optics_mode(self, episode: Mapping[str, Any]) -> str:
        return "table" if episode.get("joint_mesh", "reduced") == "reduced" else "direct"

    def make_sim(self, mechanics: Any, episode: Mapping[str, Any]) -> JointSim:
        return JointSim(mechanics, episode.get("joint_mesh", "reduced"))

    def sim_metadata(self, sim: JointSim) -> dict[str, Any]:
        return {"joint_dynamics": sim.model.dynamics.switches(),
                "joint_mesh": sim.mesh_mode,
                "joint_mesh_shell": dict(sim.hifi.settings) if sim.mesh_mode == "shell" else None,
                "joint_mesh_shell_failures": int(sim.shell_failures)}

    def channel_subsets(self, robot: Robot) -> dict[str, tuple[str, ...]]:
        """The paper's joint study: one LDR in one bellows, all LDRs of one bellows, all."""
        chambers = [tuple(m.name for m in c.ldrs) for c in robot.sensors.chambers]
        first = chambers[0]
        return {"1 LDR in 1 bellows": first[:1], f"{len(first)} LDRs in 1 bellows": first,
                f"{len(first)} LDRs in {len(chambers)} bellows": tuple(ch for c in chambers for ch in c)}

    def calibrate(self, robot: Robot) -> Any:
        """Fit the reduced bellows laws to the shell model of one bellows (softsense calibrate)."""
        from softsense.sim.calibrate import calibrate_bellows

        return calibrate_bellows(robot.mechanics)


def load_joint(robot: str | Path = "joint", overrides: Mapping[str, Any] | None = None) -> Any:
    """The mechanics model (``softsense.sim.joint.JointModel``) of a joint robot, with ``overrides``
    of its robot table (``{"mechanics": {...}}``): a shortcut for
    ``load_robot(robot, {"robot": overrides}).mechanics``."""
    from softsense.robots.base import load_robot

    r = load_robot(robot, {"robot": dict(overrides)} if overrides else None)
    if not isinstance(r.kind, JointKind):
        raise ConfigError(f"robot {str(robot)!r} is not a joint (kind {r.kind.name!r})")
    return r.mechanics
