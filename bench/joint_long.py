"""One long joint episode in one process (issue #15): wall time of ``softsense simulate joint``
for a whole episode, start-up and writing included, and where the time goes.

    .venv/bin/python bench/joint_long.py [--duration 300] [--seed 1] [--cold]

Runs the CLI in a fresh process twice (the first warms the numba and optics-table caches; with
--cold the measured run gets an empty NUMBA_CACHE_DIR, i.e. compiles every kernel), then the
same episode in this process under cProfile for the split. Prints JSON: wall and CPU seconds of
the measured CLI run, the real-time factor, the machine load, and the in-process seconds of the
mechanics, optics lookup (exact direct fallback included), LDR electronics and writing.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import subprocess
import sys
import tempfile
import time


def _cli(duration: float, seed: int, out: str, env: dict) -> tuple[float, float]:
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "softsense.cli", "simulate", "joint", "--duration", str(duration), "--seed",
                    str(seed), "--out", out, "--fresh"], check=True, env=env, capture_output=True)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cold", action="store_true", help="measured run with an empty NUMBA_CACHE_DIR")
    args = ap.parse_args()
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as d:
        _cli(1.0, 99, d, env)  # warm-up: numba cache, optics tables
        if args.cold:
            env["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="numba-cold-")
        load = os.getloadavg()[0]
        wall, cpu = _cli(args.duration, args.seed, d, env)
        from softsense.synth.commands import simulate_to_files

        simulate_to_files("joint", duration=1.0, seed=99, out=d, reuse=False)
        pr = cProfile.Profile()
        pr.enable()
        rec = simulate_to_files("joint", duration=args.duration, seed=args.seed, out=d, reuse=False)[0]
        pr.disable()
    st = pstats.Stats(pr).stats
    cum = {}
    for (fn, _, name), v in st.items():
        for key, (f_end, n_end) in {"mechanics": ("sim/joint.py", "step_frames"),
                                    "optics_lookup": ("synth/tables.py", "lookup_pose_batch"),
                                    "exact_direct": ("synth/tables.py", "_exact_direct_batch"),
                                    "ldr_electronics": ("optics/ldr.py", "simulate_sensors")}.items():
            if fn.endswith(f_end) and name == n_end:
                cum[key] = round(cum.get(key, 0.0) + v[3], 3)
    frames = int(round(args.duration * 100))
    out = {"duration_s": args.duration, "cold": args.cold, "cli_wall_s": round(wall, 2), "cli_cpu_s": round(cpu, 2),
           "real_time_factor": round(args.duration / wall, 1), "load_1min": round(load, 2),
           "in_process": {"simulate_s": round(rec["simulate_s"], 2), "write_s": round(rec["write_s"], 2),
                          **{k + "_s": v for k, v in cum.items()},
                          "mechanics_us_per_frame": round(1e6 * cum.get("mechanics", 0.0) / frames, 1)},
           "goal_real_time_factor": 40}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
