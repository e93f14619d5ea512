"""``softsense simulate``: synthetic Vicon captures, one file per episode.

``softsense simulate ROBOT --duration SECONDS --seed N --out DIR [--episodes K]
[--sequence train|test] [--set key=value ...] [--config FILE] [--workers K] [--format csv|c3d] [--randomize [RANGES.toml]]``

Each episode is written as ``DIR/<robot>_<sequence>_<seed>_<episode>.csv`` (Nexus CSV: Devices
with the LDR counts, pressures and loads at 1000 Hz, then Trajectories at 100 Hz) with its
metadata sidecar (``.softsense.json``: robot, layout, seed, episode, sequence, the full config,
softsense version; with ``--randomize`` also the episode's draw, ``randomization``, and its
``rest_levels``: the median counts of a 3 s simulated rest recording of the episode's own build
and of the nominal build, :mod:`softsense.synth.rest`, which ``softsense dataset`` uses to
rest-calibrate the episode), plus ``DIR/simulate.json`` recording the command's config and seed. The
output is the same for a given seed and config whatever ``--workers`` is.
"""

from __future__ import annotations

import argparse
import logging
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from collections.abc import Mapping
from typing import Any

import numpy as np

from softsense._io import echo
from softsense.errors import ConfigError

__all__ = ["configure_simulate", "run_simulate", "simulate_to_files"]

log = logging.getLogger(__name__)

#: robot time of one episode at most (one day; longer runs are several episodes)
MAX_EPISODE_S = 86400.0
#: local worker processes at most (a cluster scheduler is the way to more)
MAX_WORKERS = 256


def configure_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("robot", help="robot asset name (joint, membrane, gripper, ...) or a robot TOML path")
    p.add_argument("--duration", type=float, required=True, help="robot time per episode, seconds")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--episodes", type=int, default=1, help="number of episodes (default 1)")
    p.add_argument("--sequence", choices=("train", "test"), default="train",
                   help="actuation sequence family (test differs from train, as in the paper)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. robot.mechanics.cable_length_mm=70 (repeatable)")
    p.add_argument("--config", help="TOML/JSON file of overrides (same tree as --set)")
    p.add_argument("--fresh", action="store_true",
                   help="simulate every episode again (default: keep episode files an earlier, interrupted run "
                        "wrote from the same config and seed, after reading them back)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--format", choices=("csv", "c3d"), default="csv", help="capture format (default Nexus CSV)")
    p.add_argument("--randomize", nargs="?", const="", default=None, metavar="RANGES.toml",
                   help="domain randomisation: draw per-episode overrides from the robot's ranges "
                        "(assets/randomize/<robot>.toml, or this file); recorded in each capture")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the episodes as Dask tasks: a scheduler address (tcp://host:8786), a scheduler "
                        "file (.json), or 'local' for a LocalCluster of --workers processes; episodes already "
                        "written and verified (read back, seed/episode/config match) are skipped")


def _episode_path(out: Path, robot: str, sequence: str, seed: int, episode: int, fmt: str) -> Path:
    stem = Path(robot).stem
    return out / f"{stem}_{sequence}_s{seed}_e{episode:03d}.{fmt}"


def config_sha256(cfg: Mapping[str, Any]) -> str:
    """Hash of a merged config's public tree (robot, sensors, episode): what an episode file must
    have been made from to be reused."""
    from softsense.synth.episode import _config_sha256

    return _config_sha256({k: cfg[k] for k in ("robot", "sensors", "episode")})


def _verified_record(job: dict[str, Any]) -> dict[str, Any] | None:
    """The record of an episode file already written by the same job (same robot config, seed,
    episode, sequence and duration; it reads back whole), else None."""
    from softsense.capture import read_capture
    from softsense.errors import SoftsenseError

    path = Path(job["path"])
    if not path.is_file():
        return None
    try:
        cap = read_capture(path)
    except (SoftsenseError, OSError, ValueError):
        return None
    md = cap.metadata or {}
    config = job["config"]
    if job.get("randomize") is not None:  # the episode was made from its own drawn config
        from softsense.synth.randomize import episode_config

        config = episode_config(config, job["randomize"], job["seed"], job["episode"], job["sequence"])[0]
    want = {"seed": job["seed"], "episode": job["episode"], "sequence": job["sequence"],
            "duration_s": job["duration"], "config_sha256": config_sha256(config)}
    if any(md.get(k) != v for k, v in want.items()) or cap.markers is None:
        return None
    if job.get("nominal_rest") is not None:  # a randomised episode records its rest levels
        rest = md.get("rest_levels")
        if not isinstance(rest, Mapping) or rest.get("nominal") != job["nominal_rest"]["levels"] or \
                rest.get("duration_s") != job["nominal_rest"]["duration_s"] or \
                rest.get("seed") != _rest_seed(job):
            return None
    return {"path": str(path), "episode": job["episode"], "frames": int(cap.markers.n_frames),
            "nonconverged": int(md.get("nonconverged_frames", 0)), "gaps": int(cap.markers.n_gaps),
            "simulate_s": 0.0, "write_s": 0.0, "skipped": True}


def _worker_init(parent_pid: int) -> None:
    """In each worker process: leave Ctrl-C to the parent (which stops the pool), and exit when
    the parent is gone (SIGKILL of the parent must not leave workers writing files)."""
    import os
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(3)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _clean_stale_parts(out: Path, stems: list[str]) -> int:
    """Remove temporary files (``.<name>.*.part``) an interrupted run left for these episodes."""
    n = 0
    for stem in stems:
        for p in out.glob(f".{stem}.*.part"):
            p.unlink(missing_ok=True)
            n += 1
    return n


def _rest_seed(job: Mapping[str, Any]) -> int:
    from softsense.synth.rest import episode_rest_seed

    return episode_rest_seed(job["seed"], job["episode"], job["sequence"])


def _nominal_rest(cfg: Mapping[str, Any], channels: tuple[str, ...]) -> dict[str, Any]:
    """The nominal build's rest levels (once per run, :data:`softsense.synth.rest.NOMINAL_REST_SEED`)."""
    from softsense.synth.rest import NOMINAL_REST_SEED, REST_DURATION_S, rest_levels_of

    lv = rest_levels_of(cfg, duration_s=REST_DURATION_S, seed=NOMINAL_REST_SEED)
    return {"levels": [float(v) for v in lv], "channels": list(channels), "duration_s": REST_DURATION_S,
            "seed": NOMINAL_REST_SEED}


def _run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Simulate and write one episode (runs in a worker process)."""
    from softsense.capture.io import write_capture
    from softsense.synth import simulate_episode

    t0 = time.perf_counter()
    config, rand = job["config"], None
    if job.get("randomize") is not None:  # per-episode overrides (softsense.synth.randomize)
        from softsense.synth.randomize import episode_config

        config, rand = episode_config(config, job["randomize"], job["seed"], job["episode"], job["sequence"])
    res = simulate_episode(job["robot"], duration_s=job["duration"], seed=job["seed"], episode=job["episode"],
                           sequence=job["sequence"], config=config)
    if rand is not None:
        res.capture.metadata["randomization"] = rand
    nom = job.get("nominal_rest")
    if nom is not None:  # the rest levels of this episode's build and of the nominal one
        from softsense.synth.rest import rest_record

        res.capture.metadata["rest_levels"] = rest_record(config, nom["levels"], nom["channels"],
                                                          seed=_rest_seed(job), duration_s=nom["duration_s"],
                                                          nominal_seed=nom["seed"])
    t1 = time.perf_counter()
    write_capture(res.capture, job["path"])
    t2 = time.perf_counter()
    return {"path": str(job["path"]), "episode": job["episode"], "frames": int(res.capture.markers.n_frames),
            "nonconverged": int((~res.converged).sum()), "gaps": int(res.capture.markers.n_gaps),
            "simulate_s": t1 - t0, "write_s": t2 - t1}


def simulate_to_files(robot: str, *, duration: float, seed: int, out: str | Path, episodes: int = 1,
                      sequence: str = "train", overrides: Any = None, workers: int = 1,
                      fmt: str = "csv", on_done=None, reuse: bool = True, randomize: Any = None,
                      scheduler: str | None = None) -> list[dict[str, Any]]:
    """Simulate ``episodes`` episodes and write them under ``out``; returns one record per episode.

    The config is built and validated once, before any work (ConfigError on a bad value).
    ``on_done(record)`` is called as each episode finishes. ``reuse``: an episode file already
    there from the same config, seed, episode, sequence and duration that reads back whole is
    kept (an interrupted run resumes); False simulates every episode again. ``randomize``: None,
    ``""`` (the robot's ranges), a ranges TOML path or a
    :class:`softsense.synth.randomize.Randomization`: per-episode overrides drawn from it (such
    episodes are made from their own drawn config, so an earlier file is reused only if it was
    drawn the same). ``scheduler``: run the episodes as Dask tasks (:func:`_run_dask`;
    ``"local"`` = a LocalCluster of ``workers`` processes).
    """
    from softsense.provenance import provenance, to_json
    from softsense._io import atomic_open
    from softsense.robots import load_robot

    from softsense._io import check_output_dir

    if not (np.isfinite(duration) and 0 < duration <= MAX_EPISODE_S):
        raise ConfigError(f"--duration must be a positive number of seconds up to {MAX_EPISODE_S:g} per episode "
                          f"(split longer runs into --episodes), got {duration!r}")
    if not 0 <= int(seed) < 2 ** 63:
        raise ConfigError(f"--seed must be an integer in 0 .. 2^63 - 1, got {seed}")
    if not 1 <= episodes <= 1_000_000:
        raise ConfigError(f"--episodes must be in 1 .. 1000000, got {episodes}")
    if not 1 <= workers <= MAX_WORKERS:
        raise ConfigError(f"--workers must be in 1 .. {MAX_WORKERS}, got {workers}")
    check_output_dir(out, "the captures")
    rb = load_robot(robot, overrides)
    cfg = dict(rb.config)  # validated once, before any work
    if randomize is not None and not hasattr(randomize, "ranges"):
        from softsense.synth.randomize import load_randomization

        randomize = load_randomization(rb, randomize or None)
    nominal_rest = None if randomize is None else _nominal_rest(cfg, tuple(rb.channels))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [{"robot": robot, "duration": float(duration), "seed": int(seed), "episode": e, "sequence": sequence,
             "config": cfg, "path": _episode_path(out, robot, sequence, seed, e, fmt), "randomize": randomize,
             "nominal_rest": nominal_rest}
            for e in range(episodes)]
    n_stale = _clean_stale_parts(out, [Path(j["path"]).name for j in jobs])
    if n_stale:
        log.info("removed %d temporary file(s) of an interrupted run in %s", n_stale, out)
    records: list[dict[str, Any]] = []
    todo = []
    for job in jobs:  # episodes already written and verified by an earlier (interrupted) run are kept
        rec = _verified_record(job) if reuse else None
        if rec is not None:
            records.append(rec)
            if on_done:
                on_done(rec)
        else:
            todo.append(job)
    if scheduler:
        records += _run_dask(todo, scheduler, workers, on_done)
    elif workers == 1 or len(todo) <= 1:
        for job in todo:
            rec = _run_one(job)
            records.append(rec)
            if on_done:
                on_done(rec)
    else:
        import multiprocessing as mp
        import os

        pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                   initializer=_worker_init, initargs=(os.getpid(),))
        try:
            futs = [pool.submit(_run_one, job) for job in todo]
            for fut in as_completed(futs):
                rec = fut.result()
                records.append(rec)
                if on_done:
                    on_done(rec)
        except BaseException:
            # Ctrl-C or a failed episode: stop at once; finished episodes stay, the in-flight ones
            # leave only temporary files (removed by the next run)
            procs = list(getattr(pool, "_processes", {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(timeout=5)
            raise
        pool.shutdown(wait=True)
    records.sort(key=lambda r: r["episode"])
    summary = provenance(tool="softsense simulate", config={k: cfg[k] for k in ("robot", "sensors", "episode")},
                         seed=int(seed), robot=robot, sequence=sequence, duration_s=float(duration),
                         episodes=records, randomization=None if randomize is None else randomize.record(),
                         nominal_rest_levels=nominal_rest)
    with atomic_open(out / f"simulate_{Path(robot).stem}_{sequence}_s{seed}.json", "w") as fh:
        fh.write(to_json(summary))
    return records


def _dask_one(job: dict[str, Any]) -> dict[str, Any]:
    """One episode as a Dask task: pinned threads, skip when verified, else simulate + write."""
    from softsense.learn.cluster import prepare_worker

    prepare_worker(1)
    return _verified_record(job) or _run_one(job)


def _run_dask(jobs: list[dict[str, Any]], scheduler: str, workers: int, on_done) -> list[dict[str, Any]]:
    """The episodes as Dask tasks (keys name the files: resubmitting the same episode is one task)."""
    from softsense.learn.cluster import dask_client, run_tasks

    records: list[dict[str, Any]] = []

    def done(_i: int, rec: dict[str, Any]) -> None:
        records.append(rec)
        if on_done:
            on_done(rec)

    with dask_client(None if scheduler == "local" else scheduler, workers=workers) as client:
        run_tasks(client, _dask_one, jobs, keys=[f"simulate-{Path(j['path']).name}" for j in jobs], on_done=done)
    return records


def run_simulate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from softsense.config import load_config_file, parse_sets

    # applied in order over the defaults, each layer checked against the keys it may change
    overrides: list[dict[str, Any]] = []
    if args.config:
        overrides.append(load_config_file(args.config))
    if args.sets:
        overrides.append(parse_sets(args.sets))
    console = Console(stderr=True)
    t0 = time.perf_counter()
    with Progress(TextColumn("simulate {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=False,
                  disable=not console.is_terminal) as prog:
        task = prog.add_task(args.robot, total=args.episodes)
        records = simulate_to_files(args.robot, duration=args.duration, seed=args.seed, out=args.out,
                                    episodes=args.episodes, sequence=args.sequence, overrides=overrides or None,
                                    workers=args.workers, fmt=args.format, reuse=not args.fresh,
                                    randomize=args.randomize, scheduler=args.scheduler,
                                    on_done=lambda r: prog.advance(task))
    wall = time.perf_counter() - t0
    robot_time = args.duration * sum(1 for r in records if not r.get("skipped"))
    for r in records:
        echo(f"{r['path']}: {r['frames']} frames, {r['gaps']} marker gaps, "
              f"{r['nonconverged']} non-converged frames, "
              + ("kept (written earlier from the same config and seed)" if r.get("skipped") else f"{r['simulate_s']:.1f} s"))
    echo(f"{len(records)} episode(s), {robot_time:.1f} s robot time in {wall:.1f} s "
          f"(real-time factor {robot_time / wall:.3g})")
    return 0


