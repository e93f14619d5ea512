"""The live view: HTTP routes and SSE in-process; the page in headless Chromium (Playwright)."""

from __future__ import annotations

import json
import shutil
import urllib.request

import numpy as np
import pytest

from softsense.runtime.device import SyntheticSource, VirtualDevice
from softsense.runtime.liveview import LiveView

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def test_routes_and_sse():
    n = {"k": 0}

    def snap():
        n["k"] += 1
        return {"kind": "rigid", "seq": n["k"], "gap": False,
                "geometry": {"R": np.eye(3).ravel().tolist(), "T": [0, 0, 0.06], "radius": 0.045}, "stats": {}}

    view = LiveView(snap, fps=50).start()
    try:
        page = urllib.request.urlopen(view.url, timeout=10).read().decode()
        assert "/app.js" in page and "<canvas" in page and "http" not in page.replace(view.url, "").split("<body>")[1]
        js = urllib.request.urlopen(view.url + "app.js", timeout=10).read().decode()
        assert "softsenseStats" in js and "EventSource" in js
        assert "http://" not in js and "https://" not in js  # nothing fetched from elsewhere
        state = json.loads(urllib.request.urlopen(view.url + "state", timeout=10).read())
        assert state["kind"] == "rigid"
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(view.url + "../etc/passwd", timeout=10)
        with urllib.request.urlopen(view.url + "events", timeout=10) as resp:
            assert resp.headers["Content-Type"] == "text/event-stream"
            seqs = []
            while len(seqs) < 3:
                line = resp.readline().decode()
                if line.startswith("data: "):
                    seqs.append(json.loads(line[6:])["seq"])
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
    finally:
        view.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not shutil.which(CHROMIUM):
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, headless=True,
                                                   args=FLAGS)
        yield ctx
        ctx.close()


@pytest.mark.parametrize("name", ["fnn_rigid", "fnn_bezier"])
def test_page_renders_live_mesh(tmp_path, model_dirs, live_procs, browser, name):
    link = tmp_path / "ttySS"
    with VirtualDevice(SyntheticSource(12, seed=5), link=link):
        live = live_procs("--port", str(link), "--model", str(model_dirs[name]), "--rate", "50",
                          "--view", "--view-port", "0")
        url = live.wait_for("live: view at").split()[-1]
        assert url.startswith("http://127.0.0.1:")
        page = browser.new_page()
        requests = []
        page.on("request", lambda r: requests.append(r.url))
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_function("window.softsenseStats && window.softsenseStats.framesRendered > 0 "
                               "&& window.softsenseStats.geometrySignature !== null", timeout=30_000)
        s1 = page.evaluate("({...window.softsenseStats})")
        page.wait_for_function(f"window.softsenseStats.lastSeq > {s1['lastSeq']} + 50 && "
                               f"window.softsenseStats.framesRendered > {s1['framesRendered']} + 3", timeout=30_000)
        s2 = page.evaluate("({...window.softsenseStats})")
        kind = page.evaluate("window.softsenseStats.kind")
        lat = page.text_content("#s-lat")
        # the canvas has been drawn on (not blank)
        drawn = page.evaluate("""() => { const c = document.getElementById('scene');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""")
        page.close()
        assert live.interrupt() == 0
    assert not errors
    assert kind == ("rigid" if name.endswith("rigid") else "surface")
    assert s2["geometrySignature"] != s1["geometrySignature"]  # the mesh moved
    assert s2["eventsReceived"] > s1["eventsReceived"]
    assert drawn > 1000
    assert "ms" in lat
    assert all(u.startswith(url) for u in requests), requests  # everything served by our server
