"""Where users wait (issue #15), this tree side by side with a baseline revision, in one run.

Prints one JSON object with, for ``this`` tree and for ``--baseline`` (a git revision, checked
out with ``git archive`` into a temporary folder and run from there with the same interpreter):

* ``startup``: wall seconds of a fresh ``softsense --help`` (best of 5); import-to-first-work,
  the wall seconds of a fresh process that imports the CLI and ``simulate``'s module, what
  ``softsense simulate`` does before its handler runs (best of 5); the imports that
  ``softsense simulate joint --duration 0.1`` pays on its way (``python -X importtime``, sum of
  the top-level imports, also those made lazily at first use); that process's wall time on the
  first run after install (empty caches: numba compiles its kernels, the optics tables are built)
  and on a second run (warm caches);
* ``simulate``: single-process real-time factor (robot seconds / wall seconds of the whole
  ``softsense simulate ROBOT --duration S`` process: start-up, mechanics, optics, electronics,
  virtual Vicon, writing the Nexus CSV) for 60 s and 300 s joint episodes and a 30 s membrane
  episode, after one warm-up run per robot as long as its first measured run (another seed),
  which fills the numba and optics-table caches (each tree has its own cache folders, made fresh
  for this run; kernels that only some frames need compile on first use);
* ``capture_io``: ``bench/capture_io.py --minutes 10 --old BASELINE`` (write and read MB/s of a
  10-minute capture, both revisions' Nexus writer/reader, same bytes checked), run once;
* ``latency``: ``bench/learn_speed.py --sections latency`` of each tree (batch-1 p50/p99 of the
  LSTM and FNN through ONNX Runtime, numpy, TorchScript / torch.onnx export and eager torch;
  the baseline has only the paths it had);
* ``live``: ``bench/live_latency.py --duration D`` of each tree (end-to-end p99 at 1 kHz), unless
  ``--no-live``.

Usage::

    .venv/bin/python bench/speed.py [--baseline 2d12512] [--sections startup,simulate,capture_io,latency,live]
        [--live-s 20] [--quick]

The default baseline, 2d12512, is ``main`` when issue #15 was filed. The physics of the
simulator has grown since (joint dynamics, datasheet LDR electronics, the two-body membrane), so
the simulate rows compare the shipped simulators of both dates, not the same model. Goals (issue
#15): start-up <= 0.5 s; joint >= 40x on 300 s in one process; membrane >= 5x; LSTM p99 <= 0.1 ms
and >= 3x faster than numpy; FNN p99 <= 0.03 ms; live p99 no worse than ~0.5 ms. The machine's
load average is recorded at start and end: figures from a loaded machine are not comparable.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_BASELINE = "2d12512"
SECTIONS = ("startup", "simulate", "capture_io", "latency", "live")


def _env(tree: Path, cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    env["SOFTSENSE_CACHE"] = str(cache / "softsense")
    env["NUMBA_CACHE_DIR"] = str(cache / "numba")
    return env


def _run(cmd: list[str], env: dict[str, str], cwd: Path, timeout: float = 3600) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    # SIGINT back to its default in the child: started from a background shell (nohup ... &) it is
    # ignored, inherited, and Python then installs no KeyboardInterrupt handler, so the live
    # bench could not stop its `softsense live` with SIGINT
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                       preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return time.perf_counter() - t, p


def _last_json(text: str) -> dict:
    """The last top-level JSON object printed on stdout (the bench scripts print one)."""
    start = text.rfind("\n{")
    start = 0 if start < 0 and text.startswith("{") else start + 1
    return json.loads(text[start:])


def _fail(p: subprocess.CompletedProcess) -> dict:
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [""]
    return {"error": f"exit {p.returncode}: {tail[0][:200]}"}


def startup(tree: Path, env: dict[str, str], work: Path) -> dict:
    help_s = []
    for _ in range(5):
        dt, p = _run([sys.executable, "-m", "softsense.cli", "--help"], env, work)
        if p.returncode:
            return _fail(p)
        help_s.append(dt)
    # import-to-first-work: a fresh process up to the point where `simulate` starts working (the
    # CLI and the subcommand's module imported, as `softsense simulate` does before its handler)
    ready = ("import importlib, softsense.cli as c; "
             "importlib.import_module(c.COMMANDS['simulate'][0].split(':')[0])")
    ready_s = []
    for _ in range(5):
        dt, p = _run([sys.executable, "-c", ready], env, work)
        if p.returncode:
            return {"help_s": round(min(help_s), 3), **_fail(p)}
        ready_s.append(dt)
    cmd = ["-m", "softsense.cli", "simulate", "joint", "--duration", "0.1", "--seed", "1"]
    # first run: this tree's caches are empty (numba compiles every kernel, optics tables are built)
    cold, p = _run([sys.executable, *cmd, "--out", str(work / "startup_cold")], env, work)
    if p.returncode:
        return {"help_s": round(min(help_s), 3), **_fail(p)}
    dt, p = _run([sys.executable, "-X", "importtime", *cmd, "--out", str(work / "startup")], env, work)
    if p.returncode:
        return {"help_s": round(min(help_s), 3), **_fail(p)}
    top = [m for m in re.finditer(r"import time:\s+(\d+) \|\s+(\d+) \| (\S.*)$", p.stderr, re.M)]
    imports_us = sum(int(m.group(2)) for m in top)
    heavy = sorted(((int(m.group(2)), m.group(3).strip()) for m in top), reverse=True)[:5]
    return {"help_s": round(min(help_s), 3), "simulate_import_to_first_work_s": round(min(ready_s), 3),
            "simulate_imports_s": round(imports_us / 1e6, 3),
            "simulate_0.1s_first_run_s": round(cold, 2), "simulate_0.1s_warm_s": round(dt, 2),
            "heaviest_top_level_imports_s": {name: round(us / 1e6, 3) for us, name in heavy}}


def simulate(tree: Path, env: dict[str, str], work: Path, runs: list[tuple[str, float]]) -> dict:
    res = {}
    warmed = set()
    for robot, dur in runs:
        if robot not in warmed:  # as long as the first measured run: every kernel compiled and cached
            _, p = _run([sys.executable, "-m", "softsense.cli", "simulate", robot, "--duration", f"{min(dur, 60.0):g}",
                         "--seed", "99", "--out", str(work / f"warm_{robot}")], env, work)
            if p.returncode:
                res[f"{robot}_{dur:g}s"] = _fail(p)
                continue
            warmed.add(robot)
        out = work / f"{robot}_{dur:g}"
        dt, p = _run([sys.executable, "-m", "softsense.cli", "simulate", robot, "--duration", f"{dur:g}",
                      "--seed", "1", "--out", str(out)], env, work)
        if p.returncode:
            res[f"{robot}_{dur:g}s"] = _fail(p)
            continue
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        res[f"{robot}_{dur:g}s"] = {"wall_s": round(dt, 2), "real_time_factor": round(dur / dt, 2),
                                    "output_MB": round(size / 1e6, 1)}
    return res


def bench_script(tree: Path, env: dict[str, str], work: Path, script: str, args: list[str]) -> dict:
    path = tree / "bench" / script
    if not path.exists():
        return {"error": f"{script} does not exist in this revision"}
    _, p = _run([sys.executable, str(path), *args], env, work)
    if p.returncode:
        return _fail(p)
    try:
        return _last_json(p.stdout)
    except ValueError:
        return {"error": "no JSON on stdout"}


def _pick_latency(d: dict) -> dict:
    """p50/p99 per model and path from learn_speed's latency section (both revisions' layouts)."""
    lat = d.get("latency", d)
    out = {}
    for model, paths in lat.items() if isinstance(lat, dict) else ():
        if not isinstance(paths, dict):
            continue
        row = {}
        for name, v in paths.items():
            if isinstance(v, dict) and "p99_ms" in v:
                row[name] = {"p50_ms": v.get("p50_ms"), "p99_ms": v["p99_ms"]}
        if row:
            out[model] = row
    return out or lat


def _pick_live(d: dict) -> dict:
    """End-to-end latency per model from live_latency's ``runs`` (both revisions' layouts)."""
    out = {}
    for run in d.get("runs", []) if isinstance(d.get("runs"), list) else []:
        lat = run.get("latency", {})
        out[str(run.get("model", "?")).split(" ")[0]] = {
            "p50_ms": lat.get("p50_ms"), "p99_ms": lat.get("p99_ms"), "max_ms": lat.get("max_ms"),
            "missing_predictions": run.get("missing_predictions"),
            "device_dropped_frames": run.get("device_dropped_frames"), "backend": run.get("live_backend")}
    return out or {k: v for k, v in d.items() if k == "error"} or d


def measure(tree: Path, cache: Path, sections: set[str], args) -> dict:
    env = _env(tree, cache)
    work = Path(tempfile.mkdtemp(prefix="speed-", dir=cache))
    res: dict = {}
    if "startup" in sections:
        res["startup"] = startup(tree, env, work)
    if "simulate" in sections:
        runs = [("joint", 6.0), ("membrane", 3.0)] if args.quick else [("joint", 60.0), ("joint", 300.0), ("membrane", 30.0)]
        res["simulate"] = simulate(tree, env, work, runs)
    if "latency" in sections:
        extra = ["--calls", "200", "--repeats", "1"] if args.quick else []
        res["latency"] = _pick_latency(bench_script(tree, env, work, "learn_speed.py", ["--sections", "latency", *extra]))
    if "live" in sections:
        res["live"] = _pick_live(bench_script(tree, env, work, "live_latency.py", ["--duration", f"{args.live_s:g}"]))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision to compare with ('' for none)")
    ap.add_argument("--sections", default=",".join(SECTIONS))
    ap.add_argument("--live-s", type=float, default=20.0, help="seconds per model of the live bench")
    ap.add_argument("--no-live", action="store_true")
    ap.add_argument("--quick", action="store_true", help="short episodes and few calls (a smoke test of the bench)")
    args = ap.parse_args()
    sections = set(args.sections.split(",")) - ({"live"} if args.no_live else set())
    unknown = sections - set(SECTIONS)
    if unknown:
        ap.error(f"unknown sections {sorted(unknown)}; expected some of {SECTIONS}")
    report: dict = {"load_average_start": os.getloadavg(), "cpus": os.cpu_count(),
                    "this": {"revision": _rev("HEAD")}, "baseline": {"revision": args.baseline or None}}
    with tempfile.TemporaryDirectory(prefix="softsense-speed-") as tmp:
        tmp = Path(tmp)
        trees = {"this": ROOT}
        if args.baseline:
            base = tmp / "baseline"
            base.mkdir()
            arch = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline], capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(base)], input=arch, check=True)
            trees["baseline"] = base
        for name, tree in trees.items():
            cache = tmp / f"cache-{name}"
            cache.mkdir()
            report[name].update(measure(tree, cache, sections, args))
        if "capture_io" in sections:
            env = _env(ROOT, tmp / "cache-this")
            cargs = ["--minutes", "1" if args.quick else "10"] + (["--old", args.baseline] if args.baseline else [])
            report["capture_io"] = bench_script(ROOT, env, ROOT, "capture_io.py", cargs)
    report["load_average_end"] = os.getloadavg()
    json.dump(report, sys.stdout, indent=1)
    print()
    return 0


def _rev(ref: str) -> str | None:
    p = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref], capture_output=True, text=True)
    return p.stdout.strip() or None


if __name__ == "__main__":
    sys.exit(main())
