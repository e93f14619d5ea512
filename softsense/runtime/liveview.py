"""The live view: a small HTTP server on 127.0.0.1 that shows the predicted shape in a browser.

Stdlib only (``http.server``); the page, its JavaScript renderer and styles are files in
``softsense/runtime/static/`` served by this server (no CDN, no network). Routes:

* ``/`` (index.html), ``/app.js``, ``/style.css``: the page
* ``/events``: Server-Sent Events, one ``data: <json>`` snapshot per update (at most ``fps``/s)
* ``/state``: the current snapshot as JSON (for scripts and tests)

Snapshot JSON: ``{"kind": "rigid"|"surface"|"none", "seq", "gap", "geometry": {...},
"traces": {"channels", "seq", "values" (C lists of counts, oldest first)}, "stats": {...}}``;
rigid geometry ``{"R": 9 floats row-major, "T": 3 floats m, "radius": m}``; surface geometry
``{"rows", "cols", "points": rows*cols*3 floats m, row-major}``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["LiveView", "build_snapshot"]

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
          "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 4)


class LiveView:
    """Serve the live view.

    Parameters
    ----------
    snapshot : callable returning the current snapshot dict (see module docstring), or None
    host, port : where to listen (port 0 picks a free port; see :attr:`url`)
    fps : most SSE updates per second per client
    """

    def __init__(self, snapshot: Callable[[], dict[str, Any]], *, host: str = "127.0.0.1", port: int = 0,
                 fps: float = 20.0):
        self.snapshot = snapshot
        self.fps = float(fps)
        self._stop = threading.Event()
        view = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, fmt, *args):  # route to logging, not stderr
                log.debug("http: " + fmt, *args)

            def _send(self, code: int, body: bytes, ctype: str) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):  # noqa: N802 - http.server API
                path = self.path.split("?", 1)[0]
                if path in _FILES:
                    name, ctype = _FILES[path]
                    self._send(200, (STATIC / name).read_bytes(), ctype)
                elif path == "/state":
                    self._send(200, json.dumps(view._safe_snapshot()).encode(), "application/json")
                elif path == "/events":
                    view._stream(self)
                else:
                    self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

        self.httpd = ThreadingHTTPServer((host, port), Handler)
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def _safe_snapshot(self) -> dict[str, Any]:
        try:
            return self.snapshot()
        except Exception:  # noqa: BLE001 - never break the page
            log.exception("snapshot failed")
            return {"kind": "none", "seq": None, "stats": {}}

    def _stream(self, h: BaseHTTPRequestHandler) -> None:
        h.send_response(200)
        h.send_header("Content-Type", "text/event-stream")
        h.send_header("Cache-Control", "no-store")
        h.send_header("Connection", "close")
        h.end_headers()
        h.close_connection = True
        period = 1.0 / self.fps
        last_key = None
        last_beat = 0.0
        try:
            h.wfile.write(b"retry: 1000\n\n")
            h.wfile.flush()
            while not self._stop.is_set():
                t = time.monotonic()
                snap = self._safe_snapshot()
                key = (snap.get("seq"), json.dumps(snap.get("stats"), sort_keys=True))
                if key != last_key:
                    h.wfile.write(b"data: " + json.dumps(snap, separators=(",", ":")).encode() + b"\n\n")
                    h.wfile.flush()
                    last_key = key
                    last_beat = t
                elif t - last_beat > 5:
                    h.wfile.write(b": keepalive\n\n")
                    h.wfile.flush()
                    last_beat = t
                self._stop.wait(max(0.0, period - (time.monotonic() - t)))
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass

    def start(self) -> "LiveView":
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="softsense-liveview", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)


def build_snapshot(*, predictor=None, reader=None, channels=None, radius: float = 0.045,
                   trace_samples: int = 2000, trace_decimate: int = 10, extra_stats: dict | None = None) -> dict:
    """Snapshot dict from a :class:`LivePredictor` and a :class:`SerialReader` (either may be None)."""
    snap: dict[str, Any] = {"kind": "none", "seq": None, "gap": False, "geometry": None}
    res = None if predictor is None else predictor.latest
    if res is not None:
        snap["seq"] = res.seq
        snap["gap"] = res.gap
        if res.R is not None:
            snap["kind"] = "rigid"
            snap["geometry"] = {"R": np.round(res.R.ravel(), 6).tolist(), "T": np.round(res.T, 6).tolist(),
                                "radius": radius}
        else:
            g = res.grid
            snap["kind"] = "surface"
            snap["geometry"] = {"rows": int(g.shape[0]), "cols": int(g.shape[1]),
                                "points": np.round(g.ravel(), 5).tolist()}
    stats: dict[str, Any] = {}
    if reader is not None:
        rs = reader.stats
        d = rs.decoder
        stats.update(connected=rs.connected, connects=rs.connects, disconnects=rs.disconnects, frames=rs.frames,
                     crc_errors=d.crc_errors, lost_frames=d.lost_frames, seq_gaps=d.seq_gaps,
                     bytes_skipped=d.bytes_skipped, layout_rejects=rs.layout_rejects)
        ring = reader.ring
        if ring is not None and ring.count:
            seq, vals = ring.last(trace_samples)
            vals = vals[::-1][::trace_decimate][::-1]  # keep the newest sample
            snap["traces"] = {"channels": list(channels) if channels else [f"ch{i + 1}" for i in range(vals.shape[1])],
                              "seq": int(seq[-1]), "values": vals.T.astype(int).tolist()}
            if snap["seq"] is None:
                snap["seq"] = int(seq[-1])
    if predictor is not None:
        ps = predictor.stats
        stats.update(predictions=ps.predictions, published=ps.published,
                     latency_p50_ms=_finite(ps.latency_p50_s * 1e3), latency_p99_ms=_finite(ps.latency_p99_s * 1e3))
    if extra_stats:
        stats.update(extra_stats)
    snap["stats"] = stats
    return snap
