"""Reduced quasi-static model of the soft continuum joint (three bellows, a cable, a payload).

Geometry (robot frame, docs/architecture.md): origin at the centroid of the bottom marker
triangle, z up; the bottom frame is fixed, the bottom attachment plane and the bottom markers lie
in z = 0. Bellows i (i = 0, 1, 2 for markers B1..B3) sits on a circle of radius
``bellows_circle_radius`` at the angle of marker B_i (90, 210, 330 degrees). The moving top frame
has pose ``(R, p)``: its origin is the centre of its attachment plane (where the cable is tied and
the top markers lie), its axes coincide with the robot frame's at rest.

State: the top frame pose, parameterised by ``q = (phi, p)`` with ``R = exp(phi)`` (rotation
vector, rad) and ``p`` (m). Each bellows is a uniform-strain element
(:mod:`softsense.sim.bellows`): since both of its attachment frames are parallel to their
frames, its relative rotation is ``R`` and its twist is ``(phi, J_l(phi)^-1 d_i)`` with the chord
``d_i = p + R a_i - b_i``.

Energy (J), minimised over q::

    E(q) = sum_i [U_ax(s_i, p_i) + U_stop(s_i) + 1/2 k_s |v_xy,i|^2 + 1/2 (k_b + k_bp p_i)|phi_xy|^2
                  + 1/2 k_t phi_z^2]  -  m g . (p + R c)  -  F . (p + R x_F)

with the cable a one-sided constraint ``|p| <= L_c`` (it goes slack, never stretches); its
tension is the Lagrange multiplier. Newton on the 6 DOF (analytic gradient, Hessian by central
differences of the analytic gradient evaluated in one batched call), active-set for the cable,
warm-started from the previous state, retried with input substeps when it does not converge.

Gravity is ``model.gravity`` in the robot frame (default (0, 0, -9.81) m/s^2: the robot stands
upright; :mod:`softsense.sim.mocap` places it in the lab by a yaw + translation).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from softsense.assets import load_robot_toml, marker_layout
from softsense.errors import ConfigError
from softsense.sim.bellows import BellowsLaws, _coeffs, hat, so3_exp, so3_left_jacobian, so3_left_jacobian_inv

__all__ = [
    "JointModel",
    "JointState",
    "JointInputs",
    "StepResult",
    "load_joint",
    "joint_rest_state",
    "joint_state_from_q",
    "step",
    "solve_equilibrium",
    "joint_energy",
    "joint_gradient",
    "bellows_twists",
    "bellows_lengths",
    "joint_marker_positions",
]

log = logging.getLogger(__name__)

_MM = 1e-3
_KPA = 1e3
_G = 1e-3
_DEG = np.pi / 180.0

# [mechanics] keys: name -> (default, kind). kind: "pos" > 0, "nonneg" >= 0, "int", "vec3", "any"
_MECH_KEYS: dict[str, tuple[Any, str]] = {
    "bellows_circle_radius_mm": (25.0, "pos"),
    "bellows_outer_diameter_mm": (40.0, "pos"),
    "bellows_inner_diameter_mm": (27.0, "pos"),
    "bellows_wall_thickness_mm": (1.5, "pos"),
    "bellows_convolutions": (6, "int"),
    "bellows_free_length_mm": (50.0, "pos"),
    "bellows_solid_length_mm": (22.0, "pos"),
    "compression_stop_stiffness_N_per_mm": (50.0, "pos"),
    "cable_length_mm": (55.0, "pos"),
    "top_frame_mass_g": (40.0, "nonneg"),
    "top_frame_com_mm": ([0.0, 0.0, 4.0], "vec3"),
    "gripper_mass_g": (120.0, "nonneg"),
    "gripper_com_mm": ([0.0, 0.0, 35.0], "vec3"),
    "payload_com_mm": ([0.0, 0.0, 70.0], "vec3"),
    "payload_max_g": (500.0, "nonneg"),
    "gravity_m_per_s2": ([0.0, 0.0, -9.81], "vec3"),
    "burst_pressure_kPa": (100.0, "pos"),
}
_LAW_KEYS: dict[str, tuple[Any, str]] = {
    "axial_stiffness_N_per_mm": (2.0, "pos"),
    "axial_cubic": (0.5, "nonneg"),
    "axial_pressure_stiffening_N_per_mm_per_kPa": (0.005, "nonneg"),
    # absent = pi (mean radius)^2 from the diameters
    "area_eff_mm2": (None, "pos"),
    "area_slope": (0.0, "any"),
    "bending_stiffness_Nmm_per_deg": (1.0, "pos"),
    "bending_pressure_stiffening_Nmm_per_deg_per_kPa": (0.01, "nonneg"),
    "torsion_stiffness_Nmm_per_deg": (10.0, "pos"),
    "shear_stiffness_N_per_mm": (0.5, "pos"),
}
_SOLVER_KEYS: dict[str, tuple[Any, str]] = {
    "tolerance_N": (1e-7, "pos"),
    "max_iterations": (30, "int"),
    "max_substeps": (16, "int"),
    "max_step_rotation_deg": (10.0, "pos"),
    "max_step_translation_mm": (5.0, "pos"),
}
_MESH_KEYS: dict[str, tuple[Any, str]] = {
    "rings_per_convolution": (8, "int"),
    "n_around": (24, "int"),
}


def _check_section(name: str, given: dict[str, Any], keys: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    if not isinstance(given, dict):
        raise ConfigError(f"[{name}] must be a table")
    unknown = sorted(set(given) - set(keys))
    if unknown:
        raise ConfigError(f"[{name}]: unknown key(s) {unknown}; known: {sorted(keys)}")
    out: dict[str, Any] = {}
    for k, (default, kind) in keys.items():
        v = given.get(k, default)
        if v is None:
            out[k] = None
            continue
        if kind == "vec3":
            arr = np.asarray(v, dtype=np.float64)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ConfigError(f"[{name}] {k} must be 3 finite numbers, got {v!r}")
            out[k] = arr
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"[{name}] {k} must be a number, got {v!r}")
        if kind == "int":
            if int(v) != v or v < 1:
                raise ConfigError(f"[{name}] {k} must be a positive integer, got {v!r}")
            out[k] = int(v)
            continue
        v = float(v)
        if not np.isfinite(v):
            raise ConfigError(f"[{name}] {k} must be finite, got {v!r}")
        if kind == "pos" and not v > 0:
            raise ConfigError(f"[{name}] {k} must be positive, got {v!r}")
        if kind == "nonneg" and v < 0:
            raise ConfigError(f"[{name}] {k} must be >= 0, got {v!r}")
        out[k] = v
    return out


def _merge(base: dict[str, Any], over: dict[str, Any], path: str = "") -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, f"{path}{k}.")
        else:
            out[k] = v
    return out


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class JointModel:
    """Static model of the continuum joint (SI units, robot frame). Build with :func:`load_joint`.

    Attributes
    ----------
    laws : per-bellows stiffness laws (identical bellows)
    bottom_attach : (3, 3) float64, m, robot frame: bellows i's bottom attachment centre (row i)
    top_attach : (3, 3) float64, m, top-frame coordinates: bellows i's top attachment centre
    solid_length : m, bellows length where the folds touch (compression stop)
    stop_stiffness : N/m, axial rate of the compression stop
    cable_length : m, frame centre to frame centre
    top_mass : kg, top frame + gripper (without payload); top_com : (3,) m, top-frame coordinates
    payload_com : (3,) m, top-frame coordinates; payload_max : kg
    gravity : (3,) m/s^2, robot frame
    burst_pressure : Pa; inputs above it raise ConfigError
    bottom_markers : (3, 3) m, robot frame (B1 B2 B3); top_markers : (3, 3) m, top-frame coords (T1 T2 T3)
    marker_names : ("B1", "B2", "B3", "T1", "T2", "T3") in layout order
    cavity_inner_radius, cavity_outer_radius : m, valley and crest radius of the inner surface
    convolutions : number of convolutions; mesh_rings_per_convolution, mesh_n_around : mesh resolution
    tolerance : N, equilibrium residual (forces, torques / circle radius); max_iterations,
    max_substeps, max_step_rotation (rad), max_step_translation (m) : solver settings
    config : the merged TOML dict in file units (for provenance)
    """

    laws: BellowsLaws
    bottom_attach: np.ndarray
    top_attach: np.ndarray
    circle_radius: float
    solid_length: float
    stop_stiffness: float
    cable_length: float
    top_mass: float
    top_com: np.ndarray
    payload_com: np.ndarray
    payload_max: float
    gravity: np.ndarray
    burst_pressure: float
    bottom_markers: np.ndarray
    top_markers: np.ndarray
    marker_names: tuple[str, ...]
    cavity_inner_radius: float
    cavity_outer_radius: float
    convolutions: int
    mesh_rings_per_convolution: int
    mesh_n_around: int
    tolerance: float
    max_iterations: int
    max_substeps: int
    max_step_rotation: float
    max_step_translation: float
    config: dict[str, Any] = field(repr=False)


class JointInputs(NamedTuple):
    """Inputs of one quasi-static frame.

    pressures : (3,) float64, Pa (gauge), bellows order B1 B2 B3
    payload_kg : float, kg, held by the gripper (0 .. payload_max)
    force : (3,) float64, N, robot frame, external push on the top frame (constant direction)
    force_point : (3,) float64, m, top-frame coordinates, where the push acts
    """

    pressures: np.ndarray
    payload_kg: float = 0.0
    force: np.ndarray = np.zeros(3)
    force_point: np.ndarray = np.zeros(3)


class JointState(NamedTuple):
    """Quasi-static state of the joint.

    rotvec : (3,) float64, rad, rotation vector of the top frame (robot frame)
    R : (3, 3) float64, rotation of the top frame, ``exp(rotvec)``
    p : (3,) float64, m, robot frame, origin of the top frame (centre of its attachment plane)
    cable_tension : float, N (0 when slack)
    cable_taut : bool, whether the cable constraint is active
    inputs : the inputs this state is in equilibrium with
    """

    rotvec: np.ndarray
    R: np.ndarray
    p: np.ndarray
    cable_tension: float
    cable_taut: bool
    inputs: JointInputs

    @property
    def q(self) -> np.ndarray:
        """(6,) float64: (rotvec rad, p m)."""
        return np.concatenate([self.rotvec, self.p])


class StepResult(NamedTuple):
    """Result of :func:`step`.

    state : the new equilibrium, or the previous state unchanged when ``converged`` is False
    converged : whether the equilibrium residual fell below ``model.tolerance``
    iterations : Newton iterations used (all substeps)
    residual : N, final scaled residual norm
    substeps : number of input increments used (1 = direct)
    """

    state: JointState
    converged: bool
    iterations: int
    residual: float
    substeps: int


def load_joint(robot: str = "joint", overrides: dict[str, Any] | None = None) -> JointModel:
    """Build the joint model from its TOML asset (mm, kPa, g, degrees -> SI), validated.

    robot : asset name or path; overrides : nested dict merged into the TOML before validation,
    e.g. ``{"mechanics": {"cable_length_mm": 65.0, "laws": {"axial_cubic": 0.0}}}``.
    Raises :class:`ConfigError` for unknown keys, out-of-range or inconsistent values.
    """
    spec = load_robot_toml(robot)
    if overrides:
        spec = _merge(spec, overrides)
    if spec.get("robot", {}).get("kind") != "joint":
        raise ConfigError(f"robot {robot!r} is not a joint (kind = {spec.get('robot', {}).get('kind')!r})")
    mech_raw = dict(spec.get("mechanics", {}))
    laws_raw = mech_raw.pop("laws", {})
    solver_raw = mech_raw.pop("solver", {})
    mesh_raw = mech_raw.pop("mesh", {})
    mech = _check_section("mechanics", mech_raw, _MECH_KEYS)
    lw = _check_section("mechanics.laws", laws_raw, _LAW_KEYS)
    sv = _check_section("mechanics.solver", solver_raw, _SOLVER_KEYS)
    ms = _check_section("mechanics.mesh", mesh_raw, _MESH_KEYS)
    if ms["n_around"] < 3 or ms["rings_per_convolution"] < 2:
        raise ConfigError("[mechanics.mesh] needs n_around >= 3 and rings_per_convolution >= 2")

    rc = mech["bellows_circle_radius_mm"] * _MM
    ro = 0.5 * mech["bellows_outer_diameter_mm"] * _MM
    ri = 0.5 * mech["bellows_inner_diameter_mm"] * _MM
    t = mech["bellows_wall_thickness_mm"] * _MM
    L0 = mech["bellows_free_length_mm"] * _MM
    if not ri < ro - t:
        raise ConfigError("bellows inner diameter must be below outer diameter minus twice the wall")
    if np.sqrt(3) * rc < 2 * ro:
        raise ConfigError(f"bellows overlap: centre spacing {np.sqrt(3) * rc * 1e3:.1f} mm < outer diameter "
                          f"{2 * ro * 1e3:.1f} mm (increase bellows_circle_radius_mm)")
    Ls = mech["bellows_solid_length_mm"] * _MM
    if not Ls < L0:
        raise ConfigError("bellows_solid_length_mm must be below bellows_free_length_mm")
    Lc = mech["cable_length_mm"] * _MM
    if not Lc > Ls:
        raise ConfigError("cable_length_mm must exceed the solid length of the bellows")
    mean_r = 0.5 * (ri + ro)
    area = lw["area_eff_mm2"] * _MM**2 if lw["area_eff_mm2"] is not None else np.pi * mean_r**2
    laws = BellowsLaws(
        free_length=L0,
        axial_stiffness=lw["axial_stiffness_N_per_mm"] / _MM,
        axial_cubic=lw["axial_cubic"],
        axial_pressure_stiffening=lw["axial_pressure_stiffening_N_per_mm_per_kPa"] / _MM / _KPA,
        area_eff=area,
        area_slope=lw["area_slope"],
        bending_stiffness=lw["bending_stiffness_Nmm_per_deg"] * _MM / _DEG,
        bending_pressure_stiffening=lw["bending_pressure_stiffening_Nmm_per_deg_per_kPa"] * _MM / _DEG / _KPA,
        torsion_stiffness=lw["torsion_stiffness_Nmm_per_deg"] * _MM / _DEG,
        shear_stiffness=lw["shear_stiffness_N_per_mm"] / _MM,
    )
    layout = marker_layout(spec)
    if layout.robot != "joint" or len(layout.names) != 6:
        raise ConfigError("joint needs the 6-marker layout B1 B2 B3 T1 T2 T3")
    ang = np.deg2rad(90.0 + np.array([0.0, 120.0, 240.0]))
    circle = np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    bottom = layout.nominal_of("bottom")
    top = layout.nominal_of("top").copy()
    top[:, 2] -= float(spec["markers"]["rest_height_mm"]) * _MM  # top-frame coordinates

    m_frame = mech["top_frame_mass_g"] * _G
    m_grip = mech["gripper_mass_g"] * _G
    m_top = m_frame + m_grip
    com = (m_frame * mech["top_frame_com_mm"] + m_grip * mech["gripper_com_mm"]) * _MM / max(m_top, 1e-300)
    return JointModel(
        laws=laws,
        bottom_attach=_frozen(rc * circle),
        top_attach=_frozen(rc * circle),
        circle_radius=rc,
        solid_length=Ls,
        stop_stiffness=mech["compression_stop_stiffness_N_per_mm"] / _MM,
        cable_length=Lc,
        top_mass=m_top,
        top_com=_frozen(com),
        payload_com=_frozen(mech["payload_com_mm"] * _MM),
        payload_max=mech["payload_max_g"] * _G,
        gravity=_frozen(mech["gravity_m_per_s2"]),
        burst_pressure=mech["burst_pressure_kPa"] * _KPA,
        bottom_markers=_frozen(bottom),
        top_markers=_frozen(top),
        marker_names=tuple(layout.names),
        cavity_inner_radius=ri,
        cavity_outer_radius=ro - t,
        convolutions=mech["bellows_convolutions"],
        mesh_rings_per_convolution=ms["rings_per_convolution"],
        mesh_n_around=ms["n_around"],
        tolerance=sv["tolerance_N"],
        max_iterations=sv["max_iterations"],
        max_substeps=sv["max_substeps"],
        max_step_rotation=sv["max_step_rotation_deg"] * _DEG,
        max_step_translation=sv["max_step_translation_mm"] * _MM,
        config=_jsonable(spec),
    )


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------

def _check_inputs(model: JointModel, inputs: JointInputs) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    pr = np.asarray(inputs.pressures, dtype=np.float64)
    if pr.shape != (3,) or not np.all(np.isfinite(pr)):
        raise ConfigError(f"pressures must be 3 finite values in Pa, got {inputs.pressures!r}")
    if np.any(pr > model.burst_pressure):
        raise ConfigError(f"pressure {pr.max() / 1e3:.1f} kPa above the burst limit "
                          f"{model.burst_pressure / 1e3:.1f} kPa")
    if np.any(pr < -101325.0):
        raise ConfigError("gauge pressure below -1 atm")
    m = float(inputs.payload_kg)
    if not (np.isfinite(m) and 0 <= m <= model.payload_max + 1e-12):
        raise ConfigError(f"payload {m} kg outside 0 .. {model.payload_max} kg")
    f = np.asarray(inputs.force, dtype=np.float64)
    x = np.asarray(inputs.force_point, dtype=np.float64)
    if f.shape != (3,) or x.shape != (3,) or not (np.all(np.isfinite(f)) and np.all(np.isfinite(x))):
        raise ConfigError("force and force_point must be 3 finite values each")
    return pr, m, f, x


def _load_terms(model: JointModel, m_pay: float, f: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray]:
    """Total mass and mass-weighted COM (top-frame coordinates) of top frame + gripper + payload."""
    mt = model.top_mass + m_pay
    if mt <= 0:
        return 0.0, np.zeros(3)
    c = (model.top_mass * model.top_com + m_pay * model.payload_com) / mt
    return mt, c


# ----------------------------------------------------------------------------------------------
# Energy and gradient (batched over q)
# ----------------------------------------------------------------------------------------------

def _vee_skew(M: np.ndarray) -> np.ndarray:
    """vee(M - M^T) for (B, 3, 3) M: sum_k x_k cross y_k when M = sum_k y_k x_k^T."""
    out = np.empty(M.shape[:-1])
    out[:, 0] = M[:, 2, 1] - M[:, 1, 2]
    out[:, 1] = M[:, 0, 2] - M[:, 2, 0]
    out[:, 2] = M[:, 1, 0] - M[:, 0, 1]
    return out


_EYE = np.eye(3)


def _kinematics(model: JointModel, q: np.ndarray):
    """Batched kinematics. q (B, 6). Rows k of the (B, 3, 3) arrays are the bellows."""
    phi = q[:, :3]
    pos = q[:, 3:]
    th2 = np.einsum("bi,bi->b", phi, phi)
    a, b, c, be, ga = _coeffs(th2)
    W = hat(phi)
    WW = W @ W
    R = _EYE + a[:, None, None] * W + b[:, None, None] * WW
    Jl = _EYE + b[:, None, None] * W + c[:, None, None] * WW
    Jinv = _EYE - 0.5 * W + be[:, None, None] * WW
    Ra = model.top_attach @ R.transpose(0, 2, 1)  # (B, 3 bellows, 3)
    d = Ra + (pos[:, None, :] - model.bottom_attach)
    v = d @ Jinv.transpose(0, 2, 1)
    return phi, pos, R, Jl, Jinv, WW, be, ga, Ra, d, v


def _axial(model: JointModel, s: np.ndarray, pr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axial energy (J) and dU/ds (N) per bellows; s (B, 3) m, pr (3,) Pa."""
    L = model.laws
    L0 = L.free_length
    e = (s - L0) / L0
    k = L.axial_stiffness + L.axial_pressure_stiffening * pr
    e2 = e * e
    U = k * L0**2 * e2 * (0.5 + 0.25 * L.axial_cubic * e2) - pr * L.area_eff * L0 * e * (1 + 0.5 * L.area_slope * e)
    dU = k * L0 * e * (1 + L.axial_cubic * e2) - pr * L.area_eff * (1 + L.area_slope * e)
    es = (model.solid_length - L0) / L0
    pen = es - e
    if np.any(pen > 0):
        pen = np.maximum(pen, 0.0)
        U = U + 0.5 * model.stop_stiffness * L0**2 * pen**2
        dU = dU - model.stop_stiffness * L0 * pen
    return U, dU


def _energy_batch(model: JointModel, q: np.ndarray, pr, m_pay, f, x) -> np.ndarray:
    phi, pos, R, Jl, Jinv, WW, be, ga, Ra, d, v = _kinematics(model, q)
    L = model.laws
    Uax, _ = _axial(model, v[..., 2], pr)
    kb = L.bending_stiffness + L.bending_pressure_stiffening * pr  # (3,)
    E = Uax.sum(axis=1)
    E = E + 0.5 * L.shear_stiffness * np.sum(v[..., :2] ** 2, axis=(1, 2))
    E = E + 0.5 * np.sum(kb) * np.sum(phi[:, :2] ** 2, axis=1) + 1.5 * L.torsion_stiffness * phi[:, 2] ** 2
    mt, c = _load_terms(model, m_pay, f, x)
    Rc = R @ c
    Rx = R @ x
    E = E - mt * ((pos + Rc) @ model.gravity) - (pos + Rx) @ f
    return E


def _grad_batch(model: JointModel, q: np.ndarray, pr, m_pay, f, x) -> np.ndarray:
    phi, pos, R, Jl, Jinv, WW, be, ga, Ra, d, v = _kinematics(model, q)
    L = model.laws
    _, dU = _axial(model, v[..., 2], pr)
    gv = np.empty_like(v)
    gv[..., :2] = L.shear_stiffness * v[..., :2]
    gv[..., 2] = dU
    u = gv @ Jinv  # rows: Jinv^T gv_k
    g_p = u.sum(axis=1)
    # d(Jinv(phi) d)/dphi with d fixed, contracted with gv and summed over the bellows
    dT = d.transpose(0, 2, 1)
    phid = (d @ phi[:, :, None])[..., 0]  # (B, 3)
    phig = (gv @ phi[:, :, None])[..., 0]
    dg = np.sum(d * gv, axis=(1, 2))
    wg = np.sum((d @ WW.transpose(0, 2, 1)) * gv, axis=(1, 2))
    part1 = 0.5 * _vee_skew(dT @ gv) \
        + be[:, None] * ((phid[:, None, :] @ gv)[:, 0] + (phig[:, None, :] @ d)[:, 0] - 2 * dg[:, None] * phi) \
        + (ga * wg)[:, None] * phi
    # through d(phi) = R(phi) a:  d(Ra)/dphi = -[Ra]x Jl  ->  Jl^T sum_k (Ra_k x u_k)
    part2 = (Jl.transpose(0, 2, 1) @ _vee_skew(u.transpose(0, 2, 1) @ Ra)[:, :, None])[..., 0]
    g_phi = part1 + part2
    kb = 3 * L.bending_stiffness + L.bending_pressure_stiffening * float(np.sum(pr))
    g_phi[:, :2] += kb * phi[:, :2]
    g_phi[:, 2] += 3 * L.torsion_stiffness * phi[:, 2]
    # gravity and push: U = -(m g + F) . p - (R c) . m g - (R x) . F
    mt, c = _load_terms(model, m_pay, f, x)
    mg = mt * model.gravity
    g_p = g_p - (mg + f)
    Rc = R @ c
    Rx = R @ x
    tau = Rc @ hat(mg) + Rx @ hat(f)  # (R c) x m g + (R x) x F
    g_phi = g_phi - (Jl.transpose(0, 2, 1) @ tau[:, :, None])[..., 0]
    return np.concatenate([g_phi, g_p], axis=1)


def joint_energy(model: JointModel, q: np.ndarray, inputs: JointInputs) -> float:
    """Potential energy E(q), J. q : (6,) float64 = (rotvec rad, p m) of the top frame (robot frame)."""
    pr, m, f, x = _check_inputs(model, inputs)
    return float(_energy_batch(model, np.asarray(q, dtype=np.float64)[None], pr, m, f, x)[0])


def joint_gradient(model: JointModel, q: np.ndarray, inputs: JointInputs) -> np.ndarray:
    """Analytic gradient dE/dq, (6,) float64: (J/rad for rotvec, N for p). q as in :func:`joint_energy`."""
    pr, m, f, x = _check_inputs(model, inputs)
    return _grad_batch(model, np.asarray(q, dtype=np.float64)[None], pr, m, f, x)[0]


_H_STEP = np.array([1e-6, 1e-6, 1e-6, 1e-7, 1e-7, 1e-7])
_PERT = np.concatenate([np.diag(_H_STEP), -np.diag(_H_STEP)])


def _grad_hess(model: JointModel, q: np.ndarray, args) -> tuple[np.ndarray, np.ndarray]:
    Q = np.concatenate([q[None], q[None] + _PERT])
    G = _grad_batch(model, Q, *args)
    H = (G[1:7] - G[7:13]) / (2 * _H_STEP[:, None])  # row j = dg/dq_j
    H = 0.5 * (H + H.T)
    return G[0], H


# ----------------------------------------------------------------------------------------------
# Solver
# ----------------------------------------------------------------------------------------------

def _scaled_norm(model: JointModel, r: np.ndarray) -> float:
    return float(np.sqrt(np.sum((r[:3] / model.circle_radius) ** 2) + np.sum(r[3:] ** 2)))


def _limit(model: JointModel, dq: np.ndarray) -> np.ndarray:
    sr = np.linalg.norm(dq[:3]) / model.max_step_rotation
    st = np.linalg.norm(dq[3:]) / model.max_step_translation
    s = max(sr, st, 1.0)
    return dq / s


class _Solve(NamedTuple):
    q: np.ndarray
    lam: float
    active: bool
    converged: bool
    iterations: int
    residual: float


def _newton(model: JointModel, q0: np.ndarray, active: bool, args) -> _Solve:
    """Newton with an active set for the cable and residual-based backtracking."""
    q = q0.copy()
    Lc = model.cable_length
    k_ref = 3 * model.laws.axial_stiffness
    tol = model.tolerance
    q_prev: np.ndarray | None = None
    dq_prev = np.zeros(6)
    res_prev = np.inf
    res = np.inf
    switches = 0
    backtracks = 0
    for it in range(1, model.max_iterations + 1):
        g, H = _grad_hess(model, q, args)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(H))):
            return _Solve(q, 0.0, active, False, it, np.inf)
        pos = q[3:]
        dist = float(np.sqrt(pos @ pos))
        if active:
            n = pos / dist
            lam = -float(n @ g[3:])
            r = g.copy()
            r[3:] += lam * n
            res = float(np.hypot(_scaled_norm(model, r), k_ref * (dist - Lc)))
        else:
            lam = 0.0
            res = _scaled_norm(model, g)
        if q_prev is not None and res > tol and res > res_prev * (1 - 1e-4) and backtracks < 12:
            dq_prev = 0.5 * dq_prev
            q = q_prev + dq_prev
            backtracks += 1
            continue
        if res < tol:
            if active and lam < 0 and switches < 6:
                active, q_prev, switches = False, None, switches + 1
                continue
            if not active and dist > Lc + 1e-12 and switches < 6:
                active, q_prev, switches = True, None, switches + 1
                continue
            if active:  # remove the (sub-tolerance) violation exactly
                q = q.copy()
                q[3:] *= Lc / dist
            return _Solve(q, max(lam, 0.0), active, True, it, res)
        backtracks = 0
        if active:
            Hc = (np.eye(3) - np.outer(n, n)) * (lam / dist)
            K = np.zeros((7, 7))
            K[:6, :6] = H
            K[3:6, 3:6] += Hc
            K[3:6, 6] = n
            K[6, 3:6] = n
            rhs = np.empty(7)
            rhs[:6] = -r
            rhs[6] = Lc - dist
            try:
                dq = np.linalg.solve(K, rhs)[:6]
            except np.linalg.LinAlgError:
                return _Solve(q, lam, active, False, it, res)
        else:
            try:
                Lh = np.linalg.cholesky(H)
                dq = -np.linalg.solve(Lh.T, np.linalg.solve(Lh, g))
            except np.linalg.LinAlgError:
                ev = np.linalg.eigvalsh(H)
                shift = abs(float(ev.min())) + 1e-3 * float(np.abs(ev).max())
                dq = -np.linalg.solve(H + shift * np.eye(6), g)
        dq = _limit(model, dq)
        q_prev, res_prev, dq_prev = q, res, dq
        q = q + dq
        if not active and float(np.linalg.norm(q[3:])) > Lc and switches < 6:
            active, q_prev, switches = True, None, switches + 1
    return _Solve(q, 0.0, active, False, model.max_iterations, res)


def joint_state_from_q(model: JointModel, q: np.ndarray, inputs: JointInputs, cable_tension: float = 0.0,
                       cable_taut: bool = False) -> JointState:
    """A :class:`JointState` from q = (rotvec rad, p m), (6,) float64 (no equilibrium solve)."""
    q = np.asarray(q, dtype=np.float64)
    return JointState(q[:3].copy(), so3_exp(q[:3]), q[3:].copy(), float(cable_tension), bool(cable_taut), inputs)


def _normalise_inputs(inputs: JointInputs) -> JointInputs:
    return JointInputs(np.asarray(inputs.pressures, dtype=np.float64).copy(), float(inputs.payload_kg),
                       np.asarray(inputs.force, dtype=np.float64).copy(),
                       np.asarray(inputs.force_point, dtype=np.float64).copy())


def solve_equilibrium(model: JointModel, inputs: JointInputs, q0: np.ndarray | None = None,
                      cable_taut: bool | None = None) -> StepResult:
    """Equilibrium from an initial guess (default: the unloaded straight pose), with substeps from zero load.

    q0 : (6,) float64 initial guess (rotvec rad, p m) or None.
    """
    if q0 is None:
        q0 = np.array([0, 0, 0, 0, 0, min(model.laws.free_length, model.cable_length)], dtype=np.float64)
    zero = JointInputs(np.zeros(3), 0.0, np.zeros(3), np.asarray(inputs.force_point, dtype=np.float64))
    taut = bool(np.linalg.norm(q0[3:]) >= model.cable_length - 1e-12) if cable_taut is None else cable_taut
    start = JointState(q0[:3].copy(), so3_exp(q0[:3]), q0[3:].copy(), 0.0, taut, zero)
    return step(model, start, inputs)


def step(model: JointModel, state: JointState, inputs: JointInputs) -> StepResult:
    """Quasi-static equilibrium for ``inputs``, warm-started from ``state``.

    If Newton fails from the full increment (NaN, iteration cap, residual), the increment from
    ``state.inputs`` to ``inputs`` is split into 2, 4, ... up to ``model.max_substeps`` substeps.
    A frame that does not converge returns ``converged=False`` and the previous state unchanged
    (never use it as data). Raises :class:`ConfigError` for inputs out of range (pressure above
    the burst limit, payload outside 0..payload_max, non-finite values).
    """
    pr, m, f, x = _check_inputs(model, inputs)
    inputs = _normalise_inputs(inputs)
    prev = _normalise_inputs(state.inputs)
    total_it = 0
    n_sub = 1
    last_res = np.inf
    while n_sub <= model.max_substeps:
        q = state.q
        active = bool(state.cable_taut)
        ok = True
        lam = state.cable_tension
        for k in range(1, n_sub + 1):
            t = k / n_sub
            args = (prev.pressures + t * (pr - prev.pressures), prev.payload_kg + t * (m - prev.payload_kg),
                    prev.force + t * (f - prev.force), x)
            sol = _newton(model, q, active, args)
            total_it += sol.iterations
            last_res = sol.residual
            if not sol.converged:
                ok = False
                break
            q, active, lam = sol.q, sol.active, sol.lam
        if ok:
            new = joint_state_from_q(model, q, inputs, lam if active else 0.0, active)
            return StepResult(new, True, total_it, float(last_res), n_sub)
        log.debug("joint step did not converge with %d substep(s) (residual %.3g N); retrying", n_sub, last_res)
        n_sub *= 2
    log.warning("joint step did not converge (residual %.3g N) for pressures %s kPa, payload %.3f kg",
                last_res, np.round(pr / 1e3, 2).tolist(), m)
    return StepResult(state, False, total_it, float(last_res), n_sub // 2)


def joint_rest_state(model: JointModel) -> JointState:
    """Equilibrium at zero pressure, zero payload, no push (gripper weight included).

    Raises RuntimeError if it does not converge (a model error, not an input error).
    """
    res = solve_equilibrium(model, JointInputs(np.zeros(3)))
    if not res.converged:
        raise RuntimeError(f"joint rest state did not converge (residual {res.residual:.3g} N)")
    return res.state


# ----------------------------------------------------------------------------------------------
# Derived quantities
# ----------------------------------------------------------------------------------------------

def bellows_twists(model: JointModel, state: JointState) -> np.ndarray:
    """Uniform-strain body twist of each bellows in its bottom attachment frame.

    Returns (3, 6) float64: row i = (omega rad (3), v m (3)); ``v[2]`` is the centre-line length.
    """
    q = state.q[None]
    phi, pos, R, Jl, Jinv, WW, be, ga, Ra, d, v = _kinematics(model, q)
    return np.concatenate([np.repeat(phi, 3, axis=0), v[0]], axis=1)


def bellows_lengths(model: JointModel, state: JointState) -> np.ndarray:
    """Centre-line arc length of each bellows, (3,) float64, m."""
    return bellows_twists(model, state)[:, 5]


def joint_marker_positions(model: JointModel, state: JointState) -> np.ndarray:
    """Marker positions, (6, 3) float64, metres, robot frame, order B1 B2 B3 T1 T2 T3.

    Bottom markers are fixed on the bottom frame, top markers move rigidly with the top frame.
    """
    top = model.top_markers @ state.R.T + state.p
    return np.concatenate([model.bottom_markers, top])
