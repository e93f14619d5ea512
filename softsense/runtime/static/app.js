// softsense live view: a small canvas-2D 3D renderer (orbit camera, painter's algorithm),
// sensor traces and counters, fed by Server-Sent Events from /events. No external code.
"use strict";
(function () {
  const stats = { framesRendered: 0, eventsReceived: 0, lastSeq: null, kind: null,
                  geometrySignature: null, connected: false, errors: 0 };
  window.softsenseStats = stats;

  const scene = document.getElementById("scene");
  const ctx = scene.getContext("2d");
  const traces = document.getElementById("traces");
  const tctx = traces.getContext("2d");
  const COLORS = ["#e6194b", "#3cb44b", "#ffe119", "#4363d8", "#f58231", "#911eb4",
                  "#46f0f0", "#f032e6", "#bcf60c", "#fabebe", "#008080", "#e6beff"];

  // ---- camera ---------------------------------------------------------------------------
  const cam = { yaw: -0.7, pitch: 0.5, dist: 0.35, target: [0, 0, 0.03] };
  function resetCamera(kind) {
    cam.yaw = -0.7; cam.pitch = 0.5;
    cam.dist = kind === "surface" ? 0.45 : 0.3;
  }
  let drag = null;
  scene.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; scene.style.cursor = "grabbing"; });
  window.addEventListener("mouseup", () => { drag = null; scene.style.cursor = "grab"; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    cam.yaw += (e.clientX - drag[0]) * 0.01;
    cam.pitch = Math.max(-1.5, Math.min(1.5, cam.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    dirty = true;
  });
  scene.addEventListener("wheel", (e) => {
    e.preventDefault();
    cam.dist *= Math.exp(e.deltaY * 0.001);
    cam.dist = Math.max(0.05, Math.min(5, cam.dist));
    dirty = true;
  }, { passive: false });
  scene.addEventListener("dblclick", () => { resetCamera(stats.kind); dirty = true; });

  // world (robot frame, metres, z up) -> camera coordinates -> screen
  function viewMatrix() {
    const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw), cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
    // camera axes: right, up, forward (towards the target)
    const fwd = [-cp * cy, -cp * sy, -sp];
    const right = [-sy, cy, 0];
    const up = [right[1] * fwd[2] - right[2] * fwd[1], right[2] * fwd[0] - right[0] * fwd[2],
                right[0] * fwd[1] - right[1] * fwd[0]];
    const eye = [cam.target[0] - fwd[0] * cam.dist, cam.target[1] - fwd[1] * cam.dist,
                 cam.target[2] - fwd[2] * cam.dist];
    return { fwd, right, up, eye };
  }
  function project(V, p) {
    const d = [p[0] - V.eye[0], p[1] - V.eye[1], p[2] - V.eye[2]];
    const x = d[0] * V.right[0] + d[1] * V.right[1] + d[2] * V.right[2];
    const y = -(d[0] * V.up[0] + d[1] * V.up[1] + d[2] * V.up[2]);
    const z = d[0] * V.fwd[0] + d[1] * V.fwd[1] + d[2] * V.fwd[2];
    const f = 1.2 * scene.height;
    const zz = Math.max(z, 1e-4);
    return [scene.width / 2 + f * x / zz, scene.height / 2 + f * y / zz, z];
  }

  // ---- geometry -------------------------------------------------------------------------
  function matVec(R, p) {
    return [R[0] * p[0] + R[1] * p[1] + R[2] * p[2], R[3] * p[0] + R[4] * p[1] + R[5] * p[2],
            R[6] * p[0] + R[7] * p[1] + R[8] * p[2]];
  }
  function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
  function lerp(a, b, t) { return [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]; }

  function drawPolyline(V, pts, color, width, closed) {
    ctx.beginPath();
    pts.forEach((p, i) => { const s = project(V, p); if (i) ctx.lineTo(s[0], s[1]); else ctx.moveTo(s[0], s[1]); });
    if (closed) ctx.closePath();
    ctx.strokeStyle = color; ctx.lineWidth = width; ctx.stroke();
  }
  function drawAxes(V, len) {
    const o = [0, 0, 0];
    [["#e55", [len, 0, 0]], ["#5e5", [0, len, 0]], ["#59f", [0, 0, len]]].forEach(([c, a]) => drawPolyline(V, [o, a], c, 2));
  }

  function drawRigid(V, g) {
    const r = g.radius || 0.045, R = g.R, T = g.T;
    const bottom = [90, 210, 330].map((a) => [r * Math.cos(a * Math.PI / 180), r * Math.sin(a * Math.PI / 180), 0]);
    const top = bottom.map((b) => add(matVec(R, b), T));
    // triangles, filled then outlined
    [[bottom, "rgba(90,110,140,0.55)"], [top, "rgba(200,140,80,0.6)"]].forEach(([tri, fill]) => {
      ctx.beginPath();
      tri.forEach((p, i) => { const s = project(V, p); if (i) ctx.lineTo(s[0], s[1]); else ctx.moveTo(s[0], s[1]); });
      ctx.closePath(); ctx.fillStyle = fill; ctx.fill();
      ctx.strokeStyle = "#ddd"; ctx.lineWidth = 1.5; ctx.stroke();
    });
    // bellows: between the markers (30, 150, 270 deg), a line with rings along it
    [30, 150, 270].forEach((a, k) => {
      const c = [0.7 * r * Math.cos(a * Math.PI / 180), 0.7 * r * Math.sin(a * Math.PI / 180), 0];
      const c2 = add(matVec(R, c), T);
      drawPolyline(V, [c, c2], COLORS[k * 4], 2.5);
      for (let i = 0; i <= 6; i++) {
        const t = i / 6, m = lerp(c, c2, t), rr = 0.22 * r, ring = [];
        for (let j = 0; j < 16; j++) {
          const th = (2 * Math.PI * j) / 16;
          const local = [rr * Math.cos(th), rr * Math.sin(th), 0];
          // ring orientation interpolated between bottom (identity) and top (R)
          const rot = add(local.map((v) => v * (1 - t)), matVec(R, local).map((v) => v * t));
          ring.push(add(m, rot));
        }
        drawPolyline(V, ring, COLORS[k * 4], 1, true);
      }
    });
    drawAxes(V, 0.02);
  }

  function heightColor(z, zmin, zmax) {
    const t = zmax > zmin ? (z - zmin) / (zmax - zmin) : 0.5;
    const r = Math.round(40 + 200 * t), g = Math.round(90 + 100 * (1 - Math.abs(t - 0.5) * 2)), b = Math.round(220 - 180 * t);
    return [r, g, b];
  }
  function drawSurface(V, g) {
    const rows = g.rows, cols = g.cols, P = g.points;
    const pt = (i, j) => { const k = 3 * (i * cols + j); return [P[k], P[k + 1], P[k + 2]]; };
    let zmin = Infinity, zmax = -Infinity;
    for (let k = 2; k < P.length; k += 3) { zmin = Math.min(zmin, P[k]); zmax = Math.max(zmax, P[k]); }
    const S = new Array(rows * cols);
    for (let i = 0; i < rows; i++) for (let j = 0; j < cols; j++) S[i * cols + j] = project(V, pt(i, j));
    const quads = [];
    for (let i = 0; i + 1 < rows; i++) for (let j = 0; j + 1 < cols; j++) {
      const a = S[i * cols + j], b = S[i * cols + j + 1], c = S[(i + 1) * cols + j + 1], d = S[(i + 1) * cols + j];
      const zc = (P[3 * (i * cols + j) + 2] + P[3 * ((i + 1) * cols + j + 1) + 2]) / 2;
      quads.push([(a[2] + b[2] + c[2] + d[2]) / 4, a, b, c, d, zc]);
    }
    quads.sort((q1, q2) => q2[0] - q1[0]); // far first
    for (const q of quads) {
      const col = heightColor(q[5], zmin, zmax);
      ctx.beginPath();
      ctx.moveTo(q[1][0], q[1][1]); ctx.lineTo(q[2][0], q[2][1]); ctx.lineTo(q[3][0], q[3][1]); ctx.lineTo(q[4][0], q[4][1]);
      ctx.closePath();
      ctx.fillStyle = `rgb(${col[0]},${col[1]},${col[2]})`; ctx.fill();
      ctx.strokeStyle = "rgba(0,0,0,0.35)"; ctx.lineWidth = 0.5; ctx.stroke();
    }
    drawAxes(V, 0.03);
  }

  // ---- traces ---------------------------------------------------------------------------
  function drawTraces(tr) {
    const W = traces.width, H = traces.height;
    tctx.clearRect(0, 0, W, H);
    if (!tr || !tr.values || !tr.values.length) return;
    let lo = Infinity, hi = -Infinity;
    tr.values.forEach((ch) => ch.forEach((v) => { lo = Math.min(lo, v); hi = Math.max(hi, v); }));
    if (hi - lo < 10) { hi += 5; lo -= 5; }
    tr.values.forEach((ch, c) => {
      tctx.beginPath();
      const n = ch.length;
      ch.forEach((v, i) => {
        const x = n > 1 ? (i / (n - 1)) * (W - 60) : 0;
        const y = H - 8 - ((v - lo) / (hi - lo)) * (H - 16);
        if (i) tctx.lineTo(x, y); else tctx.moveTo(x, y);
      });
      tctx.strokeStyle = COLORS[c % COLORS.length]; tctx.lineWidth = 1; tctx.stroke();
      tctx.fillStyle = COLORS[c % COLORS.length];
      tctx.fillText(tr.channels[c] || "", W - 55, 12 + 14 * (c % 14));
    });
  }

  // ---- state and render loop ------------------------------------------------------------
  let state = null, dirty = false, lastFpsT = performance.now(), fpsFrames = 0;
  function setText(id, v) { document.getElementById(id).textContent = v; }
  function signature(g) {
    if (!g) return null;
    const a = g.points || g.R.concat(g.T);
    let s = 0;
    for (let i = 0; i < a.length; i++) s += a[i] * ((i % 7) + 1);
    return s;
  }
  function render() {
    ctx.clearRect(0, 0, scene.width, scene.height);
    if (state && state.geometry) {
      const V = viewMatrix();
      if (state.kind === "rigid") drawRigid(V, state.geometry);
      else if (state.kind === "surface") drawSurface(V, state.geometry);
    } else {
      ctx.fillStyle = "#888"; ctx.fillText("waiting for predictions ...", 20, 30);
    }
    drawTraces(state && state.traces);
    stats.framesRendered += 1;
    fpsFrames += 1;
    const now = performance.now();
    if (now - lastFpsT > 1000) { setText("s-fps", (fpsFrames * 1000 / (now - lastFpsT)).toFixed(1)); fpsFrames = 0; lastFpsT = now; }
  }
  function loop() {
    if (dirty) { dirty = false; render(); }
    requestAnimationFrame(loop);
  }
  requestAnimationFrame(loop);

  function onSnapshot(s) {
    const firstOfKind = !state || state.kind !== s.kind;
    state = s;
    stats.eventsReceived += 1;
    stats.lastSeq = s.seq;
    stats.kind = s.kind;
    stats.geometrySignature = signature(s.geometry);
    if (firstOfKind) resetCamera(s.kind);
    const st = s.stats || {};
    setText("s-kind", s.kind + (s.gap ? " (gap)" : ""));
    setText("s-seq", s.seq === null ? "-" : String(s.seq));
    setText("s-lat", st.latency_p50_ms == null ? "-" : `${st.latency_p50_ms.toFixed(2)} / ${st.latency_p99_ms.toFixed(2)} ms`);
    setText("s-lost", st.lost_frames == null ? "-" : String(st.lost_frames));
    setText("s-crc", st.crc_errors == null ? "-" : String(st.crc_errors));
    setText("s-pred", st.predictions == null ? "-" : String(st.predictions));
    setText("s-rec", st.disconnects == null ? "-" : String(st.disconnects));
    const status = document.getElementById("status");
    const dev = st.connected === undefined ? true : st.connected;
    status.textContent = dev ? "streaming" : "device disconnected";
    status.className = dev ? "ok" : "bad";
    dirty = true;
  }

  const es = new EventSource("/events");
  es.onopen = () => { stats.connected = true; };
  es.onerror = () => {
    stats.connected = false; stats.errors += 1;
    const status = document.getElementById("status");
    status.textContent = "view server unreachable"; status.className = "bad";
  };
  es.onmessage = (ev) => {
    try { onSnapshot(JSON.parse(ev.data)); } catch (e) { stats.errors += 1; }
  };
})();
