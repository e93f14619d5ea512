import time, json, sys, tempfile
from pathlib import Path
import numpy as np
from softsense.capture import Markers, Analogs, Capture, SENSOR_DEVICE, write_nexus, read_nexus
minutes = float(sys.argv[1]) if len(sys.argv) > 1 else 10
rng = np.random.default_rng(0)
T = int(minutes * 60 * 100); k = 10
pos = rng.uniform(-0.3, 0.3, (T, 6, 3)); pos[rng.random((T, 6)) < 0.01] = np.nan
an = Analogs(rng.integers(0, 1024, (T * k, 12)).astype(float), [f"LDR{i:02d}" for i in range(1, 13)],
             [SENSOR_DEVICE] * 12, ["counts"] * 12, 1000.0, 0.0)
cap = Capture(Markers(pos, [f"joint:M{i}" for i in range(6)], 100.0, 1), an, {})
with tempfile.TemporaryDirectory() as d:
    p = Path(d) / "big.csv"
    t = time.perf_counter(); write_nexus(cap, p); tw = time.perf_counter() - t
    size = p.stat().st_size
    t = time.perf_counter(); back = read_nexus(p); tr = time.perf_counter() - t
    assert back.analogs.n_samples == T * k
print(json.dumps({"minutes": minutes, "analog_rows": T * k, "marker_rows": T, "file_mb": round(size / 1e6, 1),
                  "write_s": round(tw, 2), "read_s": round(tr, 2)}))
