"""Real-time factor of `softsense simulate` per robot: simulated seconds per wall second,
whole pipeline (mechanics, optics, LDR electronics, virtual Vicon, writing the Nexus CSV).

    .venv/bin/python bench/sim_speed.py [--joint-s 30] [--membrane-s 10] [--workers 1]

A warm-up episode runs first (numba compilation, optics table build/cache), as in a long
`simulate` run where they are paid once per process.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--joint-s", type=float, default=30.0)
    ap.add_argument("--membrane-s", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    from softsense.synth_commands import simulate_to_files

    out = {}
    for robot, dur in (("joint", args.joint_s), ("membrane", args.membrane_s)):
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            simulate_to_files(robot, duration=1.0, seed=99, out=d)
            warm = time.perf_counter() - t
            t = time.perf_counter()
            recs = simulate_to_files(robot, duration=dur, seed=1, out=d, episodes=args.workers, workers=args.workers)
            wall = time.perf_counter() - t
        robot_time = dur * args.workers
        out[robot] = {"robot_time_s": robot_time, "wall_s": round(wall, 2), "real_time_factor": round(robot_time / wall, 2),
                      "simulate_s": round(sum(r["simulate_s"] for r in recs), 2),
                      "write_s": round(sum(r["write_s"] for r in recs), 2), "warmup_s": round(warm, 2),
                      "workers": args.workers, "goal": 20 if robot == "joint" else 5}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
