"""Draw docs/fidelity.png: torchrl-ratslam next to OpenRatSLAM on the recorded traces.

Run from the repository root (about a minute on 2 cores)::

    python docs/make_fidelity_figure.py

Panels: packet trajectories (x-y, in cells) on two odometry traces, with OpenRatSLAM's order of path
integration; the experience chosen on every frame of the scripted-view corridor trace; the template id
chosen on every frame of the noisy panoramic lab-tour images. Ours is drawn as a line, OpenRatSLAM as dots.
It also prints the agreement numbers that the README's fidelity table quotes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from openratslam_traces import TRACE_DIR, read_bin, read_ini, read_out  # noqa: E402
from test_openratslam_traces import _drive, _ref_centres, _torus_error  # noqa: E402

from torchrl_ratslam.ratslam import LocalViewCells  # noqa: E402


def _unwrap(xy: np.ndarray, n: float) -> np.ndarray:
    """Break a wrapped trajectory into segments (NaN where it jumps across the seam)."""
    out = xy.astype(float).copy()
    jump = np.abs(np.diff(out, axis=0)).max(axis=1) > n / 2
    out[1:][jump] = np.nan
    return out


def _template_ids(name: str) -> tuple[np.ndarray, np.ndarray]:
    inp = read_bin(TRACE_DIR / "lv_labtour_noisy.bin.gz")
    out = read_out(TRACE_DIR / f"lv_labtour_noisy_{name}.out")
    lv = LocalViewCells(read_ini(TRACE_DIR / f"lv_{name}.ini"), 1, dtype=torch.float64)
    ids = [int(lv.step(torch.from_numpy(inp.images[i])[None])["template_id"][0]) for i in range(inp.n)]
    return np.array(ids), out["vt"]


def main() -> None:
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.4))
    ax = axes[0]
    rec, _ = _drive("pc_odo_circle", "pc_odo.ini", "numba", torch.float64, with_map=False)
    ref = _ref_centres(read_out(TRACE_DIR / "pc_odo_circle.out"))
    ax.plot(*_unwrap(rec["centre"][:, :2], 21).T, lw=1.5, label="torchrl-ratslam")
    ax.plot(*ref[::25, :2].T, ".", ms=4, color="k", label="OpenRatSLAM (every 25th frame)")
    ax.set(xlim=(0, 21), ylim=(0, 21), aspect="equal", xlabel="x (cells)", ylabel="y (cells)")
    err = _torus_error(rec["centre"], ref)
    ax.set_title(f"packet centre, circle (2,000 frames)\nlargest difference {err.max():.1e} cells")
    ax.legend(loc="lower left", fontsize=8)
    ax = axes[1]
    for trace in ["circle", "figure_eight", "reverse", "rot_exact_cell", "rot_neg_2p3_cells"]:
        rec, _ = _drive(f"pc_odo_{trace}", "pc_odo.ini", "numba", torch.float64, with_map=False)
        err = _torus_error(rec["centre"], _ref_centres(read_out(TRACE_DIR / f"pc_odo_{trace}.out")))
        ax.semilogy(np.maximum(err, 1e-17), lw=1, label=trace.replace("_", "-"))
        print(f"pose cells {trace}: max difference {err.max():.3g} cells, to frame 443 {err[:443].max():.3g}")
    ax.axvline(443, color="0.5", ls="--", lw=1)
    ax.text(455, 1e-3, "figure-eight reaches the seam:\nOpenRatSLAM loses mass there", fontsize=8)
    ax.set(xlabel="frame", ylabel="|ours - OpenRatSLAM| (cells)", ylim=(1e-17, 10))
    ax.set_title("packet centre difference, odometry traces")
    ax.legend(loc="center right", fontsize=7)
    rec, _ = _drive("pc_views_corridor_offset", "pc_views.ini", "numba", torch.float64, with_map=True)
    out = read_out(TRACE_DIR / "pc_views_corridor_offset.out")
    ax = axes[2]
    ax.plot(rec["exp_id"], lw=1.2, label="torchrl-ratslam")
    ax.plot(np.arange(len(out["exp_id"]))[::3], out["exp_id"][::3], ".", ms=3, color="k", label="OpenRatSLAM")
    same = float((rec["exp_id"] == out["exp_id"]).mean())
    ax.set(xlabel="frame", ylabel="current experience id")
    n_exp, n_link = rec["num_exps"][-1], rec["num_links"][-1]
    ax.set_title(f"experience map, scripted corridor views\n{same:.0%} of frames agree, {n_exp} experiences")
    print(f"experience map: {same:.1%} frames agree; {n_exp} experiences, {n_link} links")
    ids, ref_ids = _template_ids("pano")
    ax = axes[3]
    ax.plot(ids, lw=1.2, label="torchrl-ratslam")
    ax.plot(np.arange(len(ref_ids))[::3], ref_ids[::3], ".", ms=3, color="k", label="OpenRatSLAM")
    same = float((ids == ref_ids).mean())
    ax.set(xlabel="frame", ylabel="template id")
    ax.set_title(f"local view, noisy panoramic lab tour\n{same:.0%} of {len(ids)} frames agree")
    print(f"local view pano: {same:.1%} of {len(ids)} frames agree, {ids.max() + 1} templates")
    axes[2].legend(loc="upper left", fontsize=8)
    fig.suptitle("torchrl-ratslam (lines) against OpenRatSLAM's own output (dots), float64", y=1.0)
    fig.tight_layout()
    path = ROOT / "docs" / "fidelity.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
