"""Fast per-frame optics: all chambers of a robot in one vectorised pass.

Same physics as ``transport`` (direct term with visibility, first diffuse + glossy bounce),
organised for speed:

* everything that depends only on topology and the layout is precomputed once
  (``build_fast_optics``): padded per-chamber face tables, patch clustering, a static set of
  LED-side sample points per face (faces near a source are split, the levels fixed from the
  rest shape), sensor positions in their body frames, LED lobes;
* per frame: LED -> sample-point illuminance (exact per sample), summed into per-patch
  *flux* (energy is conserved however coarse the patches), then the patch -> LDR gather with
  the patch's area vector (projected area), visibility per patch, all chambers stacked
  (C, ...) in padded arrays; one ray-engine build and one occlusion query for the frame.

Compared with ``transport.chamber_irradiance(geometry="faces")`` the approximation is the
patch-level gather kernel and specular lobe (distances and angles from patch centroids);
its error is measured in tests and reported by bench/optics_speed.py.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from softsense.errors import ConfigError
from softsense.optics.layout import SensorLayout, chamber_sensors, surface_model
from softsense.optics.rays import RayEngine, make_engine
from softsense.optics.transport import (ChamberMesh, Irradiance, face_geometry, group_faces, split_lens,
                                        subdivision_points)

__all__ = ["FastOptics", "build_fast_optics", "fast_frame_irradiance"]

_EPS = 1e-6


@dataclass(frozen=True, eq=False)
class FastOptics:
    """Precomputed static arrays of a robot for ``fast_frame_irradiance`` (C chambers, padded
    sizes F faces, S samples, P patches, L LED points, K LDRs, Q face points, G gather points).
    Positions are metres in the frame of the sensor's body; see build_fast_optics."""

    n_vertices: tuple[int, ...]
    faces: np.ndarray  # (C, F, 3) int64 global vertex ids (0 on padding)
    face_patch: np.ndarray  # (C, F) int64, P on padding (a dropped bin)
    s_face: np.ndarray  # (C, S) int64
    s_bary: np.ndarray  # (C, S, 3) float64
    s_frac: np.ndarray  # (C, S) float64 share of the face area (0 on padding)
    s_patch: np.ndarray  # (C, S) int64
    rep_face: np.ndarray  # (C, P) int64
    s_rho: np.ndarray  # (C, S) albedo of each sample's face
    s_f0: np.ndarray  # (C, S)
    s_gloss: np.ndarray  # (C, S)
    bodies: tuple[str, ...]
    led_body: np.ndarray  # (C, L) int64
    led_pos: np.ndarray  # (C, L, 3)
    led_dir: np.ndarray  # (C, L, 3)
    led_i0: np.ndarray  # (C, L) cd, 0 on padding
    led_m: np.ndarray  # (C, L, NL)
    led_w: np.ndarray  # (C, L, NL)
    rx_body: np.ndarray  # (C, K)
    rx_pts: np.ndarray  # (C, K, Q, 3)
    rx_nrm: np.ndarray  # (C, K, 3)
    rx_valid: np.ndarray  # (C, K) bool
    rx_w: np.ndarray  # (Q,)
    n_gather: int
    layout: SensorLayout


def _body_frame(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    Ti = np.linalg.inv(T)
    return p @ Ti[:3, :3].T + Ti[:3, 3]


def build_fast_optics(layout: SensorLayout, rest_meshes: Sequence[ChamberMesh], rest_poses: Mapping[str, np.ndarray],
                      *, n_patches: int = 128, element_angle: float = 0.35, max_level: int = 2) -> FastOptics:
    """Precompute a robot's fast optics from its layout and one (rest) frame.

    rest_meshes : one ChamberMesh per chamber (topology is fixed from here on);
    rest_poses : the body poses of that frame (for the sample-point refinement);
    n_patches : visibility/gather patches per chamber; element_angle (rad), max_level : LED-side
    sample refinement (a face is split until each piece subtends <= element_angle from the
    nearest LED or LDR it exchanges light with, at rest; the levels then stay fixed).
    """
    C = len(layout.chambers)
    if len(rest_meshes) != C:
        raise ConfigError(f"{len(rest_meshes)} meshes for {C} chambers")
    surf = surface_model(layout)
    lens_r = layout.p("led.lens_radius_mm").scalar() * 1e-3
    bodies = tuple(sorted(layout.bodies))
    per = []
    off = 0
    for ci, m in enumerate(rest_meshes):
        v = np.asarray(m.vertices, dtype=np.float64)
        f = np.asarray(m.faces, dtype=np.int64)
        part = np.minimum(np.asarray(m.part, dtype=np.int64), 1)
        grp = group_faces(v, f, part, n_patches)
        cen, area, nin = face_geometry(v, f)
        leds, rx = chamber_sensors(layout, ci, rest_poses)
        leds, parent = split_lens(leds, lens_r, layout.options["lens_points"])
        # the same rule as transport's subdiv="auto": split a face until each piece subtends
        # <= element_angle from the nearest LED or LDR it exchanges light with
        dmin = np.full(len(f), np.inf)
        for x, ax in zip(np.concatenate([leds.positions, rx.positions]), np.concatenate([leds.directions, rx.normals])):
            dv = cen - x
            dd = np.sqrt(np.einsum("fk,fk->f", dv, dv))
            act = (dv @ ax > 0.02 * dd) & (-np.einsum("fk,fk->f", dv, nin) > 0.02 * dd)
            dmin = np.where(act, np.minimum(dmin, dd), dmin)
        with np.errstate(divide="ignore", invalid="ignore"):
            lev = np.ceil(np.log2(np.maximum(np.sqrt(2 * area) / (np.maximum(dmin, 1e-9) * element_angle), 1.0)))
        lev = np.clip(np.nan_to_num(lev, nan=0.0), 0, max_level).astype(np.int64)
        sf, sb, sw = [], [], []
        for k in np.unique(lev):
            idx = np.flatnonzero(lev == k)
            bary = subdivision_points(int(k))
            sf.append(np.repeat(idx, len(bary)))
            sb.append(np.tile(bary, (len(idx), 1)))
            sw.append(np.full(len(idx) * len(bary), 1.0 / len(bary)))
        # sensors in body frames
        mounts_l = layout.chambers[ci].leds
        lb = np.array([bodies.index(mounts_l[j].body) for j in parent])
        T_l = [np.asarray(rest_poses.get(bodies[b], np.eye(4)), dtype=np.float64) for b in lb]
        lp = np.array([_body_frame(T, p) for T, p in zip(T_l, leds.positions)])
        ld = np.array([T[:3, :3].T @ d for T, d in zip(T_l, leds.directions)])
        mounts_r = layout.chambers[ci].ldrs
        rb = np.array([bodies.index(mm.body) for mm in mounts_r])
        pts, w = rx.points()
        T_r = [np.asarray(rest_poses.get(bodies[b], np.eye(4)), dtype=np.float64) for b in rb]
        rp = np.array([_body_frame(T, p) for T, p in zip(T_r, pts)])
        rn = np.array([T[:3, :3].T @ n for T, n in zip(T_r, rx.normals)])
        per.append(dict(f=f + off, fp=grp.face_patch, rep=grp.rep_face, P=grp.n_patches, part=part,
                        sf=np.concatenate(sf), sb=np.concatenate(sb), sw=np.concatenate(sw),
                        lb=lb, lp=lp, ld=ld, i0=leds.i0_cd, lm=leds.lobe_m, lw=leds.lobe_w,
                        rb=rb, rp=rp, rn=rn, w=w))
        off += len(v)
    F = max(len(d["f"]) for d in per)
    S = max(len(d["sf"]) for d in per)
    P = max(d["P"] for d in per)
    L = max(len(d["i0"]) for d in per)
    K = max(len(d["rb"]) for d in per)
    NL = max(d["lm"].shape[1] for d in per)
    Q = len(per[0]["w"])
    faces = np.zeros((C, F, 3), np.int64)
    face_patch = np.full((C, F), P, np.int64)
    s_face = np.zeros((C, S), np.int64)
    s_bary = np.zeros((C, S, 3))
    s_frac = np.zeros((C, S))
    s_patch = np.full((C, S), P, np.int64)
    rep = np.zeros((C, P), np.int64)
    p_rho, p_f0, p_g = np.zeros((C, S)), np.zeros((C, S)), np.zeros((C, S))
    led_body = np.zeros((C, L), np.int64)
    led_pos, led_dir = np.zeros((C, L, 3)), np.tile([0, 0, 1.0], (C, L, 1))
    led_i0, led_m, led_w = np.zeros((C, L)), np.zeros((C, L, NL)), np.zeros((C, L, NL))
    rx_body = np.zeros((C, K), np.int64)
    rx_pts, rx_nrm, rx_valid = np.zeros((C, K, Q, 3)), np.tile([0, 0, 1.0], (C, K, 1)), np.zeros((C, K), bool)
    for c, d in enumerate(per):
        nf, ns, npch, nl, nk = len(d["f"]), len(d["sf"]), d["P"], len(d["i0"]), len(d["rb"])
        faces[c, :nf] = d["f"]
        face_patch[c, :nf] = d["fp"]
        s_face[c, :ns], s_bary[c, :ns], s_frac[c, :ns] = d["sf"], d["sb"], d["sw"]
        s_patch[c, :ns] = d["fp"][d["sf"]]
        rep[c, :npch] = d["rep"]
        pp = d["part"][d["sf"]]
        p_rho[c, :ns], p_f0[c, :ns], p_g[c, :ns] = surf.albedo[pp], surf.f0[pp], surf.gloss[pp]
        led_body[c, :nl], led_pos[c, :nl], led_dir[c, :nl], led_i0[c, :nl] = d["lb"], d["lp"], d["ld"], d["i0"]
        led_m[c, :nl, : d["lm"].shape[1]], led_w[c, :nl, : d["lw"].shape[1]] = d["lm"], d["lw"]
        rx_body[c, :nk], rx_pts[c, :nk], rx_nrm[c, :nk], rx_valid[c, :nk] = d["rb"], d["rp"], d["rn"], True
    return FastOptics(tuple(len(m.vertices) for m in rest_meshes), faces, face_patch, s_face, s_bary, s_frac, s_patch,
                      rep, p_rho, p_f0, p_g, bodies, led_body, led_pos, led_dir, led_i0, led_m, led_w, rx_body, rx_pts,
                      rx_nrm, rx_valid, per[0]["w"], int(layout.options["gather_points"]), layout)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


def fast_frame_irradiance(fo: FastOptics, meshes: Sequence[ChamberMesh], body_poses: Mapping[str, np.ndarray], *,
                          engine: str | RayEngine = "open3d", timings: dict | None = None) -> Irradiance:
    """Illuminance (lux) at every LDR channel for one frame, all chambers in one pass.

    meshes : one ChamberMesh per chamber with the topology given to build_fast_optics
    (vertices (V_c, 3) float64 m robot frame); body_poses : body name -> (4, 4) robot-frame
    pose (fixed bodies may be omitted). Returns Irradiance of (C_channels,) float64 lux.
    """
    t0 = time.perf_counter()
    if len(meshes) != len(fo.n_vertices):
        raise ConfigError(f"{len(meshes)} chamber meshes for {len(fo.n_vertices)} chambers")
    for m, nv in zip(meshes, fo.n_vertices):
        if len(m.vertices) != nv:
            raise ConfigError(f"chamber mesh has {len(m.vertices)} vertices, the fast optics were built for {nv}")
    V = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in meshes])
    poses = []
    for b in fo.bodies:
        if b in body_poses:
            poses.append(np.asarray(body_poses[b], dtype=np.float64))
        elif fo.layout.bodies.get(b) == "fixed":
            poses.append(np.eye(4))
        else:
            raise ConfigError(f"no pose given for moving body {b!r}")
    Tb = np.stack(poses)
    C, L = fo.led_i0.shape
    K, Q = fo.rx_valid.shape[1], len(fo.rx_w)
    P = fo.rep_face.shape[1]
    G = fo.n_gather
    # ---- sensors in the robot frame
    Rl, tl = Tb[fo.led_body, :3, :3], Tb[fo.led_body, :3, 3]
    lp = np.einsum("clij,clj->cli", Rl, fo.led_pos) + tl
    ld = np.einsum("clij,clj->cli", Rl, fo.led_dir)
    Rr, tr = Tb[fo.rx_body, :3, :3], Tb[fo.rx_body, :3, 3]
    rp = np.einsum("ckij,ckqj->ckqi", Rr, fo.rx_pts) + tr[:, :, None, :]
    rn = np.einsum("ckij,ckj->cki", Rr, fo.rx_nrm)
    # ---- geometry
    tri = V[fo.faces]  # (C, F, 3, 3)
    avec = -0.5 * np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])  # inward area vectors
    area = np.sqrt(_dot(avec, avec))
    cen = tri.mean(axis=2)
    ci = np.arange(C)[:, None]
    sp = np.einsum("csj,csjk->csk", fo.s_bary, tri[ci, fo.s_face])  # (C, S, 3)
    s_area = area[ci, fo.s_face] * fo.s_frac
    s_n = avec[ci, fo.s_face] / np.maximum(area[ci, fo.s_face], 1e-300)[..., None]
    vis_pt = cen[ci, fo.rep_face]  # (C, P, 3) a surface point per patch
    nb = P + 1
    S = sp.shape[1]

    def lobe(cos_t: np.ndarray) -> np.ndarray:  # (C, L, ...) cd
        c = np.clip(cos_t, 0.0, 1.0)
        ex = (slice(None), slice(None)) + (None,) * (c.ndim - 2)
        out = np.zeros_like(c)
        for j in range(fo.led_m.shape[2]):
            out += fo.led_w[:, :, j][ex] * c ** fo.led_m[:, :, j][ex]
        return out * fo.led_i0[ex]

    def any_per_patch(mask: np.ndarray) -> np.ndarray:  # (C, X, S) bool -> (C, X, P) bool
        X = mask.shape[1]
        idx = (np.arange(C)[:, None, None] * X + np.arange(X)[None, :, None]) * nb + fo.s_patch[:, None, :]
        cnt = np.bincount(idx.ravel(), weights=mask.ravel(), minlength=C * X * nb)
        return cnt.reshape(C, X, nb)[:, :, :P] > 0

    # ---- LED -> sample illuminance (C, L, S)
    d = sp[:, None] - lp[:, :, None]
    r2 = _dot(d, d)
    r = np.sqrt(r2)
    e_ls = lobe(_dot(d, ld[:, :, None]) / r) * np.clip(-_dot(d, s_n[:, None]) / r, 0.0, None) / r2
    # ---- sample -> gather point kernel cos cos A / r^2 (C, KG, S)
    gp = rp[:, :, :G].reshape(C, K * G, 3)
    gn = np.repeat(rn, G, axis=1)
    dg = sp[:, None] - gp[:, :, None]
    rg2 = _dot(dg, dg)
    rg = np.sqrt(rg2)
    ug = dg / rg[..., None]
    kern = (np.clip(_dot(ug, gn[:, :, None]), 0, None) * np.clip(-_dot(ug, s_n[:, None]), 0, None)
            * s_area[:, None] / rg2) * fo.rx_valid.repeat(G, axis=1)[..., None]
    # ---- direct (C, L, K*Q)
    qp = rp.reshape(C, K * Q, 3)
    qn = np.repeat(rn, Q, axis=1)
    dd = qp[:, None] - lp[:, :, None]
    rd2 = _dot(dd, dd)
    rd = np.sqrt(rd2)
    e_dir = lobe(_dot(dd, ld[:, :, None]) / rd) * np.clip(-_dot(dd, qn[:, None]) / rd, 0, None) / rd2
    e_dir = e_dir * np.repeat(fo.rx_valid, Q, axis=1)[:, None]
    # ---- rays: only where a patch both receives light and is seen
    need_lp = any_per_patch(e_ls > 0)
    need_gp = any_per_patch(kern > 0)
    both = need_lp.any(axis=1) & need_gp.any(axis=1)  # (C, P)
    need_lp &= both[:, None]
    need_gp &= both[:, None]
    i_d = np.nonzero(e_dir > 0)
    i_l = np.nonzero(need_lp)
    i_g = np.nonzero(need_gp)
    o1, t1 = lp[i_d[0], i_d[1]], qp[i_d[0], i_d[2]]
    o2, t2 = lp[i_l[0], i_l[1]], vis_pt[i_l[0], i_l[2]]
    o3, t3 = gp[i_g[0], i_g[1]], vis_pt[i_g[0], i_g[2]]
    org = np.concatenate([o1, o2, o3])
    seg = np.concatenate([t1, t2, t3]) - org
    sl = np.sqrt(_dot(seg, seg))
    u = seg / np.maximum(sl, 1e-300)[:, None]
    tmax = np.where(np.arange(len(sl)) < len(o1), sl - 2 * _EPS, sl * (1 - 1e-6) - 2 * _EPS)
    tmax = np.maximum(tmax, 0.0)
    t1_ = time.perf_counter()
    eng = make_engine(engine)
    eng.build(V, fo.faces.reshape(-1, 3)[area.reshape(-1) > 0])
    t2_ = time.perf_counter()
    occ = eng.occluded(org + u * _EPS, u, tmax) if len(org) else np.zeros(0, bool)
    t3_ = time.perf_counter()
    vis = ~occ
    n1, n2 = len(o1), len(o2)
    Vd = np.zeros(e_dir.shape)
    Vd[i_d] = vis[:n1]
    Vl = np.zeros((C, L, nb))
    Vl[i_l] = vis[n1:n1 + n2]
    Vg = np.zeros((C, K * G, nb))
    Vg[i_g] = vis[n1 + n2:]
    sidx = np.broadcast_to(fo.s_patch[:, None, :], e_ls.shape)
    el = e_ls * np.take_along_axis(Vl, sidx, axis=2)  # (C, L, S) lux with visibility
    kv = kern * np.take_along_axis(Vg, np.broadcast_to(fo.s_patch[:, None, :], kern.shape), axis=2)
    direct = ((e_dir * Vd).sum(axis=1).reshape(C, K, Q) * fo.rx_w).sum(axis=2)
    gw = fo.rx_w[:G] / fo.rx_w[:G].sum()
    diff_g = np.einsum("cgs,cs->cg", kv, fo.s_rho / np.pi * el.sum(axis=1))
    diffuse = (diff_g.reshape(C, K, G) * gw).sum(axis=2)
    specular = np.zeros((C, K))
    if np.any(fo.s_f0 > 0):
        w_in = -d / r[..., None]  # sample -> LED (C, L, S, 3)
        cos_i = np.clip(_dot(w_in, s_n[:, None]), 0, 1)
        refl = 2 * cos_i[..., None] * s_n[:, None] - w_in
        cos_a = np.clip(np.einsum("clsk,cgsk->clgs", refl, -ug), 0, 1)
        fres = fo.s_f0[:, None] + (1 - fo.s_f0[:, None]) * (1 - cos_i) ** 5
        lob = (fo.s_gloss[:, None, None] + 2) / (2 * np.pi) * cos_a ** fo.s_gloss[:, None, None]
        s_g = np.einsum("clgs,cls,cgs->cg", lob, fres * el, kv)
        specular = (s_g.reshape(C, K, G) * gw).sum(axis=2)
    m = fo.rx_valid
    out = Irradiance((direct + diffuse + specular)[m], direct[m], diffuse[m], specular[m])
    if timings is not None:
        t4_ = time.perf_counter()
        timings.update(plan=t1_ - t0, rebuild=t2_ - t1_, rays=t3_ - t2_, gather=t4_ - t3_, n_rays=len(org), n_samples=S)
    return out
