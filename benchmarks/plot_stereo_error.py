"""Expected stereo range error against distance for typical rigs: 6 cm and 12 cm baselines,
640 px wide images, 70 degree horizontal field of view (f = 320/tan(35°) = 457 px).

sigma_Z = Z²·sigma_d/(f·B) for a few disparity uncertainties sigma_d (0.1 px: a well-textured
object with many pixels; 0.25 px: a small or smooth one; 1 px: a single SGBM pixel), plus
the disparity itself (d = f·B/Z) on a second axis so the maximum-disparity limit shows.

    python benchmarks/plot_stereo_error.py [--out docs/img/stereo_error.png]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

WIDTH_PX = 640
HFOV_DEG = 70.0
BASELINES_M = (0.06, 0.12)
SIGMAS_PX = (0.1, 0.25, 1.0)
MAX_DISPARITY_PX = 128


def main(argv=None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "img" / "stereo_error.png"))
    args = ap.parse_args(argv)
    f_px = (WIDTH_PX / 2) / math.tan(math.radians(HFOV_DEG) / 2)
    z = np.linspace(0.2, 5.0, 400)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {0.1: "-", 0.25: "--", 1.0: ":"}
    colours = {0.06: "tab:red", 0.12: "tab:blue"}
    for b in BASELINES_M:
        z_min = f_px * b / MAX_DISPARITY_PX
        for s in SIGMAS_PX:
            sig = z * z * s / (f_px * b)
            m = z >= z_min
            ax.plot(z[m], 100 * sig[m] / z[m], styles[s], color=colours[b], label=f"B = {b * 100:.0f} cm, σd = {s} px")
        ax2.plot(z, f_px * b / z, color=colours[b], label=f"B = {b * 100:.0f} cm")
    ax.set_xlabel("distance Z (m)")
    ax.set_ylabel("1-sigma range error (% of Z)")
    ax.set_ylim(0, 10)
    ax.grid(alpha=0.3)
    ax.set_title(f"σZ/Z = Z·σd/(f·B), f = {f_px:.0f} px ({WIDTH_PX} px, {HFOV_DEG:.0f}° lens)")
    ax.legend(fontsize=7)
    ax2.axhline(MAX_DISPARITY_PX, color="grey", lw=0.8)
    ax2.text(3.0, MAX_DISPARITY_PX + 4, f"max_disparity_px {MAX_DISPARITY_PX}: nearer is unmatched", fontsize=7)
    ax2.set_xlabel("distance Z (m)")
    ax2.set_ylabel("disparity d = f·B/Z (px)")
    ax2.set_yscale("log")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=7)
    ax2.set_title("disparity")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")
    for b in BASELINES_M:
        for zz in (0.5, 1.0, 2.0):
            print(f"B {b:.2f} m, Z {zz:.1f} m: d {f_px * b / zz:6.1f} px, sigma_Z at 0.25 px {1e3 * zz * zz * 0.25 / (f_px * b):6.1f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
