"""Long-run study: ``RatSLAM`` (``maze`` preset, panoramic 64x16 templates) on a long stream of distinct
frames; time per step and resident memory over the steps.

The stream (:func:`frame`): 64x256 uint8 panoramas with structure at several scales (a random 4x16 grid
upsampled, plus 30 % pixel noise), seeded per frame. Every ``novel_every``-th step shows a new frame (a
new place: it becomes a template); the steps in between show the latest new frame again (the robot
stands), except the middle one, which revisits a random earlier place turned by a random number of
template columns (a loop closure, usually far from the current pose, at another heading). Odometry: 1 m
forward on the steps that show a new place, standing still otherwise; every image is matched, so
templates, pose-cell associations, experiences and links accumulate. The defaults (100,000 steps, a new
place every 8th: 12,500 templates) are the study reported in the README; the figures go to
``docs/figures/long_run_time.png`` and ``long_run_rss.png``.

Usage::

    python benchmarks/study_long_run.py --json /tmp/long_run.json     # the full study (~30 min here)
    python benchmarks/study_long_run.py --steps 4000 --every 200 --out /tmp/figs --backend torch
    python benchmarks/study_long_run.py --replot /tmp/long_run.json   # redraw the figures only

:func:`run_study` returns the records (also used by the slow test in ``tests/test_local_view_scale.py``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchrl_ratslam.ratslam import RatSLAM, RatSLAMConfig

FIGURES = Path(__file__).resolve().parent.parent / "docs" / "figures"
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ratslam import reset_peak_rss, rss_mb  # noqa: E402  (the one RSS reader of the benchmarks)

TEXTURES = {"smooth": 0.3, "noise": 1.0}  # the share of pixel noise in a frame


def frame(frame_id: int, seed: int = 0, turn: int = 0, texture: str = "smooth") -> torch.Tensor:
    """Frame ``frame_id`` of the stream, ``(1, 64, 256)`` uint8, turned by ``turn`` template columns (4
    pixels each); the same arguments give the same image. ``texture``: ``"smooth"`` (a random 4x16 grid
    upsampled, plus 30 % pixel noise) or ``"noise"`` (uniform pixel noise: frames differ at the finest
    scale only, so the column bounds prune little and most pairs get an exact error)."""
    if texture not in TEXTURES:
        raise ValueError(f"frame: texture={texture!r}, expected one of {sorted(TEXTURES)}")
    g = torch.Generator().manual_seed(seed * 1_000_003 + frame_id)
    coarse = torch.rand(1, 1, 4, 16, generator=g)
    img = torch.nn.functional.interpolate(coarse, size=(64, 256), mode="bilinear", align_corners=False)[0]
    share = TEXTURES[texture]
    img = (1 - share) * img + share * torch.rand(1, 64, 256, generator=g)
    return torch.roll((img * 255).to(torch.uint8), 4 * turn, dims=2)


def state_bytes(slam: RatSLAM) -> int:
    """Bytes of every tensor in the model's state dict (trimmed to what is in use)."""
    return sum(
        t.numel() * t.element_size() for t in slam.state_dict().values() if isinstance(t, torch.Tensor)
    )


def run_study(
    steps: int = 100_000,
    novel_every: int = 8,
    record_every: int = 1000,
    preset: str = "maze",
    backend: str = "auto",
    seed: int = 0,
    progress: bool = True,
    texture: str = "smooth",
) -> dict:
    """Run the stream through one ``RatSLAM`` stream; every ``record_every`` steps record the step,
    the mean and the largest step time over the window (ms; and the mean over its new-frame steps),
    the resident memory and its peak within the window (MB), the numbers of templates and experiences.

    Returns ``{"records": [...], "rss_start": MB before the first step, "state_bytes": bytes of the
    final state, "config": {...}}``. ``texture`` is that of :func:`frame`. ``steps``, ``novel_every`` and
    ``record_every`` must be integers >= 1 (``ValueError`` naming the argument otherwise).
    """
    for name, value in (("steps", steps), ("novel_every", novel_every), ("record_every", record_every)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"run_study: {name}={value!r}, expected an integer >= 1")
    if texture not in TEXTURES:
        raise ValueError(f"run_study: texture={texture!r}, expected one of {sorted(TEXTURES)}")
    slam = RatSLAM(RatSLAMConfig.from_preset(preset), batch_size=(1,), backend=backend)
    rng = torch.Generator().manual_seed(seed)
    n_novel = 0
    rss_start = rss_mb()
    reset_peak_rss()
    records: list[dict] = []
    window: list[float] = []
    novel_ms: list[float] = []
    for step in tqdm(range(steps), desc=f"long run ({preset})", disable=not progress, mininterval=2.0):
        phase = step % novel_every
        if phase == 0 or n_novel == 0:
            img, is_novel = frame(n_novel, seed, 0, texture), True
            n_novel += 1
        else:
            far = phase == novel_every // 2
            fid = int(torch.randint(0, n_novel, (1,), generator=rng)) if far else n_novel - 1
            turn = int(torch.randint(0, 64, (1,), generator=rng)) if far else 0
            img, is_novel = frame(fid, seed, turn, texture), False
        t = time.perf_counter()
        slam.step(img, vtrans=1.0 if is_novel else 0.0, vrot=0.0, dt=1.0)
        ms = 1e3 * (time.perf_counter() - t)
        window.append(ms)
        if is_novel:
            novel_ms.append(ms)
        if (step + 1) % record_every == 0 or step + 1 == steps:
            records.append(
                {
                    "step": step + 1,
                    "ms_mean": sum(window) / len(window),
                    "ms_max": max(window),
                    "ms_novel": sum(novel_ms) / len(novel_ms) if novel_ms else float("nan"),
                    "rss_mb": rss_mb(),
                    "peak_mb": rss_mb("VmHWM"),
                    "templates": int(slam.num_templates[0]),
                    "experiences": int(slam.num_exps[0]),
                }
            )
            window, novel_ms = [], []
            reset_peak_rss()
    config = {
        "steps": steps,
        "novel_every": novel_every,
        "preset": preset,
        "backend": slam.backend,
        "texture": texture,
    }
    return {"records": records, "rss_start": rss_start, "state_bytes": state_bytes(slam), "config": config}


def plot_study(result: dict, out_dir: Path = FIGURES) -> list[Path]:
    """``long_run_time.png`` (mean step time per window, and the mean over its new-frame steps) and
    ``long_run_rss.png`` (resident memory, with the templates on a second axis) in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = result["records"]
    steps = [r["step"] for r in rec]
    cfg = result["config"]
    title = (
        f"RatSLAM, {cfg['preset']} preset, {cfg['backend']} backend, {cfg.get('texture', 'smooth')} frames, "
        f"a new place every {cfg['novel_every']} steps"
    )
    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.plot(steps, [r["ms_mean"] for r in rec], label="mean step (window)")
    ax.plot(steps, [r["ms_novel"] for r in rec], label="mean step showing a new place")
    ax.set_xlabel("step")
    ax.set_ylabel("ms per step")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    time_png = out_dir / "long_run_time.png"
    fig.savefig(time_png, dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    ax.plot(steps, [r["rss_mb"] for r in rec], color="C2", label="resident memory")
    ax.plot(steps, [r["peak_mb"] for r in rec], color="C2", ls=":", label="its peak within the window")
    ax.set_xlabel("step")
    ax.set_ylabel("RSS (MB)")
    ax2 = ax.twinx()
    ax2.plot(steps, [r["templates"] for r in rec], color="C1", ls="--", label="templates")
    ax2.set_ylabel("templates")
    ax.set_title(title, fontsize=9)
    fig.legend(loc="upper left", bbox_to_anchor=(0.12, 0.88), fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    rss_png = out_dir / "long_run_rss.png"
    fig.savefig(rss_png, dpi=120)
    plt.close(fig)
    return [time_png, rss_png]


def summary(result: dict) -> str:
    """A short text summary of a study: the first and last windows, and the memory added per template
    after the first window (which includes compiling the kernels)."""
    rec = result["records"]
    first, last = rec[0], rec[-1]
    added = max(1, last["templates"] - first["templates"])
    per_template = (last["rss_mb"] - first["rss_mb"]) * 2**20 / added / 1024
    peak = max(r["peak_mb"] for r in rec)
    state_kb = result["state_bytes"] / max(1, last["templates"]) / 1024
    return (
        f"steps {last['step']:,}, templates {last['templates']:,}, experiences {last['experiences']:,}; "
        f"step time first window {first['ms_mean']:.2f} ms (new frames {first['ms_novel']:.2f} ms), "
        f"last window {last['ms_mean']:.2f} ms (new frames {last['ms_novel']:.2f} ms), largest step "
        f"{max(r['ms_max'] for r in rec):.1f} ms; RSS {result['rss_start']:.0f} MB before the first step, "
        f"{first['rss_mb']:.0f} MB after the first window, {last['rss_mb']:.0f} MB at the end (peak "
        f"{peak:.0f} MB): {per_template:.1f} KB per template added; final state "
        f"{result['state_bytes'] / 2**20:.1f} MB, {state_kb:.1f} KB per template"
    )


def print_table(result: dict) -> None:
    """The records as a markdown table, then :func:`summary`."""
    print("| step | ms/step (mean) | ms/step (max) | ms/new frame | RSS MB | peak MB | templates | exps |")
    print("|---|---|---|---|---|---|---|---|")
    for r in result["records"]:
        print(
            f"| {r['step']:,} | {r['ms_mean']:.2f} | {r['ms_max']:.1f} | {r['ms_novel']:.2f} | "
            f"{r['rss_mb']:.0f} | {r['peak_mb']:.0f} | {r['templates']:,} | {r['experiences']:,} |"
        )
    print(summary(result))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--novel-every", type=int, default=8, help="a new place every N steps")
    ap.add_argument("--every", type=int, default=1000, help="record every N steps")
    ap.add_argument("--preset", default="maze")
    ap.add_argument("--texture", default="smooth", choices=sorted(TEXTURES), help="frames: see frame()")
    ap.add_argument("--backend", default="auto", choices=("auto", "numba", "torch"))
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--out", type=Path, default=FIGURES, help="folder for the figures")
    ap.add_argument("--json", type=Path, default=None, help="also save the records to this file")
    ap.add_argument("--replot", type=Path, default=None, help="redraw the figures from saved records")
    args = ap.parse_args()
    if args.replot is not None:
        result = json.loads(args.replot.read_text())
    else:
        torch.set_num_threads(args.threads)
        t0 = time.perf_counter()
        result = run_study(
            args.steps, args.novel_every, args.every, args.preset, args.backend, texture=args.texture
        )
        result["wall_min"] = (time.perf_counter() - t0) / 60
        result["machine"] = f"{platform.processor() or platform.machine()}, torch {torch.__version__}"
        if args.json is not None:
            args.json.write_text(json.dumps(result, indent=1))
    for path in plot_study(result, args.out):
        print(f"wrote {path}")
    print(f"# {result.get('machine', '')}, wall {result.get('wall_min', float('nan')):.1f} min")
    print_table(result)


if __name__ == "__main__":
    main()
