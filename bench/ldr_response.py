"""Sensitivity of every LDR to every chamber, for both robots: a plot and JSON.

Each chamber alone is ramped from 0 to a high pressure (static equilibria, noise-free counts);
writes docs/figures/ldr_response_<robot>.png and prints JSON with each LDR's count change at
the top of the ramp of its own chamber and of the others.

    .venv/bin/python bench/ldr_response.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from softsense.synth import static_response  # noqa: E402

ROBOTS = {"joint": (3, 4, 30e3), "membrane": (4, 3, 30e3)}  # the actuation ranges


def main() -> int:
    out = Path(__file__).resolve().parents[1] / "docs" / "figures"
    out.mkdir(parents=True, exist_ok=True)
    report = {}
    for robot, (n, per, pmax) in ROBOTS.items():
        levels = np.linspace(0, pmax, 7)
        fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), sharey=True)
        rows = {}
        for k in range(n):
            P = np.zeros((len(levels), n))
            P[:, k] = levels
            r = static_response(robot, P)
            d = r.counts - r.counts[0]
            ax = axes[k]
            for c in range(d.shape[1]):
                own = c // per == k
                ax.plot(levels / 1e3, d[:, c], lw=2.0 if own else 0.8, alpha=1.0 if own else 0.5,
                        color=f"C{c // per}", label=r.channels[c] if own else None)
            ax.set_title(f"{robot}: chamber {k + 1} pressurised")
            ax.set_xlabel("pressure [kPa]")
            ax.legend(fontsize=7)
            rows[f"chamber{k + 1}"] = {"own_ldrs_delta_counts": [round(float(x), 1) for x in d[-1, per * k:per * (k + 1)]],
                                       "other_ldrs_max_abs_delta": round(float(np.delete(np.abs(d[-1]),
                                                                                       np.s_[per * k:per * (k + 1)]).max()), 1)}
        axes[0].set_ylabel("ADC count change from rest")
        fig.tight_layout()
        path = out / f"ldr_response_{robot}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        report[robot] = {"figure": str(path.relative_to(out.parents[1])), "pressure_max_kPa": pmax / 1e3, **rows}
    json.dump(report, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
