"""Live-path latency: last byte of a frame written to the pty -> its prediction received over UDP.

Runs, per model, the virtual device (this process, 12 channels at 1 kHz) and
``softsense live --rate every --publish`` (a subprocess), and measures for every sample the
time from the end of the ``os.write`` that carried its frame to the reception of its
prediction datagram (``time.monotonic``, the same clock in both processes). Models are
untrained stand-ins of the paper's sizes: LSTM 12 -> 50 hidden (joint, rigid pose) and FNN
120 -> 50 sigmoid (membrane, 5 x 5 control points -> 30 x 30 surface).

Also measured in-process: the 30 x 30 surface evaluation and pose projection per prediction,
and the binary decoder's cost per frame.

Usage::

    .venv/bin/python bench/live_latency.py [--duration 60] [--models lstm,fnn] [--realtime]
        [--trained] [--backend auto|numpy|onnx]

``--backend`` is passed to ``softsense live`` (default auto: the faster of numpy and ONNX
Runtime, timed at load); the result records which one live chose (``live_backend``).

Prints one JSON object. Goals: p99 <= 2 ms and no dropped frames over 60 s; surface <= 0.1 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from softsense.runtime.device import SyntheticSource, VirtualDevice  # noqa: E402
from softsense.runtime.model import write_standin_model  # noqa: E402
from softsense.runtime.predictor import ShapeEvaluator  # noqa: E402
from softsense.runtime.protocol import FrameDecoder, encode_frame  # noqa: E402

MODELS = {"lstm": ("lstm", "rigid"), "fnn": ("fnn", "bezier")}
_HDR = struct.Struct("<qqdd")  # seq, device_time_us, host_time_s (read), publish_time_s at offset 8


def _percentiles(x_s: np.ndarray) -> dict:
    if x_s.size == 0:
        return {"n": 0}
    ms = x_s * 1e3
    return {"n": int(ms.size), "p50_ms": round(float(np.percentile(ms, 50)), 4),
            "p90_ms": round(float(np.percentile(ms, 90)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "p999_ms": round(float(np.percentile(ms, 99.9)), 4), "max_ms": round(float(ms.max()), 4)}


def _set_realtime(prio: int) -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def _trained_model(directory: Path, kind: str, target: str) -> Path:
    """A real softsense.learn model directory of the paper's size (weights.safetensors + model.onnx),
    briefly fitted on the synthetic problem."""
    from softsense.learn import make_model, save_model, synthetic_problem

    prob = synthetic_problem(2000, target_type=target, seed=0)
    est = make_model(kind, max_epochs=2, seed=0).fit(prob.X, prob.Y, spec=prob.spec)
    channels = [f"LDR{i:02d}" for i in range(1, 13)]
    save_model(est, directory, info={"robot": "joint" if target == "rigid" else "membrane", "channels": channels,
                                     "sensor_rate": 1000.0, "marker_rate": 100.0})
    return directory


def run_one(name: str, duration: float, tmp: Path, realtime: bool, warmup_s: float = 2.0,
            trained: bool = False, backend: str = "auto") -> dict:
    kind, target = MODELS[name]
    if trained:
        model_dir = _trained_model(tmp / name, kind, target)
    else:
        model_dir = write_standin_model(tmp / name, kind=kind, target_type=target, seed=1)
    n_max = int((duration + warmup_s + 30) * 1000)
    write_t = np.full(n_max, np.nan)
    recv_t = np.full(n_max, np.nan)
    # wall-clock legs (time.time(), the clock of the message's host_time_s / publish_time_s)
    write_w = np.full(n_max, np.nan)
    read_w = np.full(n_max, np.nan)
    pub_w = np.full(n_max, np.nan)
    recv_w = np.full(n_max, np.nan)

    def on_write(seq0: int, n: int, t: float) -> None:
        if seq0 + n <= n_max:
            write_t[seq0:seq0 + n] = t
            write_w[seq0:seq0 + n] = time.time()

    link = tmp / f"tty_{name}"
    dev = VirtualDevice(SyntheticSource(12, seed=3), link=link, on_write=on_write)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    stop = threading.Event()

    def receive() -> None:
        if realtime:
            _set_realtime(20)
        while not stop.is_set():
            try:
                data = rx.recv(65536)
            except socket.timeout:
                continue
            t = time.monotonic()
            tw = time.time()
            seq, _, host_t, pub_t = _HDR.unpack_from(data, 8)
            if 0 <= seq < n_max:
                recv_t[seq] = t
                recv_w[seq] = tw
                read_w[seq] = host_t
                pub_w[seq] = pub_t

    def device() -> None:
        if realtime:
            _set_realtime(20)
        dev.run()

    dev.replug()
    threads = [threading.Thread(target=receive, daemon=True), threading.Thread(target=device, daemon=True)]
    for t in threads:
        t.start()
    cmd = [sys.executable, "-m", "softsense.runtime.commands", "live", "--port", str(link), "--model", str(model_dir),
           "--rate", "every", "--publish", f"127.0.0.1:{rx.getsockname()[1]}", "--backend", backend] \
        + (["--realtime"] if realtime else [])
    backend_line = None
    live = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"),
                            # SIGINT stops live below; a background shell may have left it ignored
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for line in live.stdout:
            if line.startswith("live: backend"):
                backend_line = line.strip()
            if line.startswith("live: predicting"):
                break
        else:
            raise RuntimeError(f"live did not start: {live.stderr.read()}")
        time.sleep(warmup_s)
        dropped0 = dev.stats.dropped
        first = int(np.nanmax(np.where(np.isnan(write_t), -1, np.arange(n_max)))) + 1  # next frame to be written
        time.sleep(duration)
        last = int(np.nanmax(np.where(np.isnan(write_t), -1, np.arange(n_max))))  # last written
        dropped1 = dev.stats.dropped
        time.sleep(0.3)  # let the last predictions arrive
    finally:
        live.send_signal(signal.SIGINT)
        try:
            out, err = live.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            live.kill()
            out, err = live.communicate()
        stop.set()
        dev.stop()
        dev.close()
        for t in threads:
            t.join(5)
        rx.close()
    sl = slice(first, last + 1)
    w, r = write_t[sl], recv_t[sl]
    sent = int(np.count_nonzero(~np.isnan(w)))
    got = ~np.isnan(r) & ~np.isnan(w)
    lat = r[got] - w[got]
    summary = [ln for ln in out.splitlines() if ln.startswith("live: ") and "frames" in ln]
    return {
        "model": f"{kind} ({'12->50 LSTM, joint pose' if kind == 'lstm' else '120->50 sigmoid FNN, membrane 30x30'})",
        "duration_s": duration,
        "live_backend": backend_line,
        "frames_sent": sent,
        "device_dropped_frames": int(dropped1 - dropped0),  # pty full during the measured window
        "predictions_received": int(got.sum()),
        "missing_predictions": int(sent - got.sum()),
        "latency": _percentiles(lat),
        "legs_wall_clock": {"write_to_read": _percentiles((read_w[sl] - write_w[sl])[got]),
                            "read_to_publish": _percentiles((pub_w[sl] - read_w[sl])[got]),
                            "publish_to_receive": _percentiles((recv_w[sl] - pub_w[sl])[got])},
        "live_summary": summary[-1] if summary else None,
        "live_stderr_tail": err.strip().splitlines()[-3:] if err.strip() else [],
    }


def pty_probe(duration: float, realtime: bool) -> dict:
    """The transport alone: frame written to the pty -> read by a thread of this process (no
    decoding, no model), to separate the kernel's pty path from the predictor."""
    import select

    dev = VirtualDevice(SyntheticSource(12, seed=3))
    n_max = int((duration + 5) * 1000)
    write_t = np.full(n_max, np.nan)
    read_t = np.full(n_max, np.nan)

    def on_write(seq0: int, n: int, t: float) -> None:
        if seq0 + n <= n_max:
            write_t[seq0:seq0 + n] = t

    dev.on_write = on_write
    dev.replug()
    fd = os.open(dev.port, os.O_RDONLY | os.O_NOCTTY)
    stop = threading.Event()

    def reader() -> None:
        if realtime:
            _set_realtime(10)
        count = 0
        buf = b""
        while not stop.is_set():
            r, _, _ = select.select([fd], [], [], 0.1)
            if not r:
                continue
            data = os.read(fd, 65536)
            t = time.monotonic()
            buf += data
            k = len(buf) // 36
            read_t[count:min(count + k, n_max)] = t
            count += k
            buf = buf[k * 36:]

    def device() -> None:
        if realtime:
            _set_realtime(20)
        dev.run(duration)

    th = [threading.Thread(target=reader, daemon=True), threading.Thread(target=device, daemon=True)]
    for t in th:
        t.start()
    th[1].join()
    time.sleep(0.2)
    stop.set()
    th[0].join(5)
    dev.close()
    os.close(fd)
    ok = ~np.isnan(write_t) & ~np.isnan(read_t)
    return {"duration_s": duration, **_percentiles(read_t[ok] - write_t[ok])}


def micro() -> dict:
    rng = np.random.default_rng(0)
    out = {}
    ev = ShapeEvaluator("bezier", (5, 5), (30, 30))
    y = rng.normal(size=(1, 75))
    for _ in range(200):
        ev.surface(y)
    ts = []
    for _ in range(5000):
        t = time.perf_counter()
        ev.surface(y)
        ts.append(time.perf_counter() - t)
    out["surface_30x30_eval"] = {"basis": ev.basis_source, **_percentiles(np.array(ts))}
    evr = ShapeEvaluator("rigid")
    yr = rng.normal(size=(1, 12))
    ts = []
    for _ in range(5000):
        t = time.perf_counter()
        evr.pose(yr)
        ts.append(time.perf_counter() - t)
    out["pose_so3_projection"] = _percentiles(np.array(ts))
    vals = rng.integers(0, 1024, (10000, 12))
    data = b"".join(encode_frame(i, i * 1000, v) for i, v in enumerate(vals))
    dec = FrameDecoder(12)
    t = time.perf_counter()
    dec.feed(data)
    bulk = time.perf_counter() - t
    frames = [data[i * 36:(i + 1) * 36] for i in range(10000)]
    dec = FrameDecoder(12)
    t = time.perf_counter()
    for f in frames:
        dec.feed(f)
    single = time.perf_counter() - t
    out["decoder"] = {"bulk_us_per_frame": round(bulk / 10000 * 1e6, 3),
                      "one_frame_per_feed_us": round(single / 10000 * 1e6, 3),
                      "frames_per_s_bulk": int(10000 / bulk)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measured seconds per model (default 60)")
    ap.add_argument("--models", default="lstm,fnn", help="comma list of lstm, fnn")
    ap.add_argument("--realtime", action="store_true", help="SCHED_FIFO for the live reader and this bench's threads")
    ap.add_argument("--backend", default="auto", choices=("auto", "numpy", "onnx"), help="live --backend (default auto)")
    ap.add_argument("--trained", action="store_true",
                    help="use softsense.learn model directories (numpy forward in live) instead of TorchScript stand-ins")
    args = ap.parse_args()
    res = {"bench": "live_latency", "rate": "every", "channels": 12, "sensor_rate_hz": 1000, "trained": args.trained, "backend": args.backend,
           "realtime": args.realtime, "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                               "loadavg_start": list(os.getloadavg())},
           "micro": micro(), "pty_transport": pty_probe(min(10.0, args.duration), args.realtime), "runs": []}
    with tempfile.TemporaryDirectory(prefix="ss_bench_") as tmp:
        for name in [m.strip() for m in args.models.split(",") if m.strip()]:
            res["runs"].append(run_one(name, args.duration, Path(tmp), args.realtime, trained=args.trained,
                                       backend=args.backend))
    res["host"]["loadavg_end"] = list(os.getloadavg())
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
