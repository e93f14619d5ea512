"""Fixtures of the runtime tests: stand-in model directories, a virtual device, a live subprocess."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import sys
import time
from pathlib import Path

import pytest

from softsense.runtime.model import write_standin_model

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def model_dirs(tmp_path_factory) -> dict[str, Path]:
    """Stand-in model directories: {kind}_{target} for kind in fnn/lstm/mvlr, target rigid/bezier."""
    root = tmp_path_factory.mktemp("models")
    out = {}
    for kind in ("fnn", "lstm", "mvlr"):
        for target in ("rigid", "bezier"):
            out[f"{kind}_{target}"] = write_standin_model(root / f"{kind}_{target}", kind=kind,
                                                          target_type=target, seed=7)
    return out


class LiveProc:
    """``python -m softsense.runtime.commands live ARGS`` with its stdout lines collected by a thread."""

    def __init__(self, *args: str):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "softsense.runtime.commands", "live", *args], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, prefix: str, timeout: float = 60.0) -> str:
        """The first stdout line starting with ``prefix`` (AssertionError on exit or timeout)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    raise AssertionError(f"live exited ({self.proc.returncode}): {self.proc.stderr.read()}")
                continue
            self.seen.append(line)
            if line.startswith(prefix):
                return line
        raise AssertionError(f"no line starting with {prefix!r} within {timeout} s; saw {self.seen}")

    def interrupt(self, timeout: float = 30.0) -> int:
        """SIGINT (Ctrl-C), wait, return the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        finally:
            self.close()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._t.join(5)

    def rest(self) -> list[str]:
        """All stdout lines not consumed yet (after exit)."""
        self._t.join(5)
        out = []
        while not self.lines.empty():
            out.append(self.lines.get())
        self.seen.extend(out)
        return out


@pytest.fixture
def live_procs():
    """Factory of :class:`LiveProc`; kills leftovers at teardown."""
    procs: list[LiveProc] = []

    def make(*args: str) -> LiveProc:
        p = LiveProc(*args)
        procs.append(p)
        return p

    yield make
    for p in procs:
        p.close()
