"""RatSLAM core speed: per-frame time of the full step and of each module.

Prints tables. Usage::

    python benchmarks/bench_ratslam.py            # CPU, 1 thread
    python benchmarks/bench_ratslam.py --device cuda --threads 0
    python benchmarks/bench_ratslam.py --only-local-view --large --cpp   # the local-view table alone

Rows: pose cells for presets irat (11x11x36), openratslam (21x21x36), virtual_tour (80x80x35) at B = 1 and
B = 32; local view matching with 1,000 and 3,000 stored 60x10 templates (+-5 shifts); experience map
update with relaxation; visual odometry; and the full ``RatSLAM.step`` (B = 1 with 1,000 templates,
B = 32 with 200 templates per stream, 21x21x36). With ``--transform`` (or ``--only-transform``) it also
times :func:`bench_transform`: env + ``RatSLAMTransform("maze")`` steps per second on the Tolman maze
(F = 8 frames per step, random actions, after a pre-map) at B = 1 and B = 30, next to the bare env.

A second table (:func:`bench_local_view_presets`) times ``LocalViewCells.match`` for every preset with
1,000 and 3,000 stored templates (``--large``: also 10,000): a revisited frame (a stored template) and
novel frames (:func:`novel_images`: frames that match nothing, but only just, so the lower bounds prune
little), with the peak resident-memory increase during the novel-frame searches. ``--cpp`` builds
``benchmarks/cpp/lv_compare.cpp`` (g++ -O2), a C++ loop of OpenRatSLAM's ``LocalViewMatch::compare``,
and times it on the same templates and frames.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import struct
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from torchrl_ratslam.ratslam import ExperienceMap, LocalViewCells, PoseCellNetwork, RatSLAM, RatSLAMConfig
from torchrl_ratslam.ratslam.visual_odometry import VisualOdometry


def timeit(fn, n: int, warmup: int = 5, device: str = "cpu") -> float:
    """Median per-call time in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    times.sort()
    return 1e3 * times[len(times) // 2]


def _images(g: torch.Generator, B: int, h: int, w: int, device) -> torch.Tensor:
    coarse = torch.rand(B, 1, 4, 16, generator=g)
    img = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear")[:, 0]
    return ((0.7 * img + 0.3 * torch.rand(B, h, w, generator=g)) * 255).to(torch.uint8).to(device)


def fill_templates(lv: LocalViewCells, n: int, g: torch.Generator) -> None:
    """Store ``n`` smooth random templates per stream (in chunks, through the public add path)."""
    c = lv.config
    for _ in range(n):
        coarse = torch.rand(lv.num_streams, 1, 3, 8, generator=g)
        v = torch.nn.functional.interpolate(
            coarse, size=(c.template_y_size, c.template_x_size), mode="bilinear"
        )
        lv._add(
            v[:, 0].to(lv.device, lv.dtype), torch.ones(lv.num_streams, dtype=torch.bool, device=lv.device)
        )


def bench_pose_cells(rows, device, n):
    for preset in ("irat", "openratslam", "virtual_tour"):
        cfg = RatSLAMConfig.from_preset(preset)
        for B in (1, 32):
            pc = PoseCellNetwork(cfg, B, device=device)
            vt = torch.full((B,), 0.3 * cfg.pc_cell_x_size, device=device)
            vr = torch.full((B,), 0.05, device=device)
            dt = torch.ones(B, device=device)
            ms = timeit(lambda pc=pc, vt=vt, vr=vr, dt=dt: pc.step(vt, vr, dt), n, device=device)
            X, _, TH = pc.shape
            rows.append(("pose cells", f"{preset} {X}x{X}x{TH}", B, ms, B / ms * 1e3))


def bench_local_view(rows, device, n, g):
    cfg = RatSLAMConfig(
        template_x_size=60, template_y_size=10, vt_shift_match=5, vt_step_match=1, vt_match_threshold=0.03
    )
    for count in (1000, 3000):
        lv = LocalViewCells(cfg, 1, device=device, capacity=count)
        fill_templates(lv, count, g)
        seen = lv.templates[:, count // 2].clone()
        novel = torch.rand(1, 10, 60, generator=g).to(device)
        for what, view in (("revisit", seen), ("novel view", novel)):
            ms = timeit(lambda lv=lv, view=view: lv.match(view), n, device=device)
            rows.append(("local view match", f"{count} templates, {what}", 1, ms, 1e3 / ms))


#: image size (H, W) fed to each preset in :func:`bench_local_view_presets` (its crop must fit)
PRESET_IMAGE_SIZES = {
    "openratslam": (60, 80),
    "irat": (240, 320),
    "stlucia": (480, 640),
    "newcollege": (120, 240),
    "virtual_tour": (64, 256),
    "lab_tour": (480, 640),
    "maze": (64, 256),
}
CPP_SOURCE = Path(__file__).with_name("cpp") / "lv_compare.cpp"


def rss_mb(key: str = "VmRSS") -> float:
    """This process's resident memory (``VmRSS``) or its peak (``VmHWM``) in MB, from /proc (nan
    elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def reset_peak_rss() -> None:
    """Restart the ``VmHWM`` peak from the current resident memory (Linux ``clear_refs``; no-op
    elsewhere)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def novel_images(cfg: RatSLAMConfig, n: int, size: tuple[int, int], g: torch.Generator) -> torch.Tensor:
    """``n`` float images ``(n, H, W)`` whose template cells (the preset's crop and blocks) are independent
    uniform values of width ``a = 4 * vt_match_threshold`` around 0.5, ``a`` scaled by ``0.5 /
    vt_normalisation`` when that is on (it rescales the view's mean 0.5 to it): two such frames differ by
    about 4/3 of the threshold at any offset, so none matches another, but only just, and the column
    bounds prune little (the hard case for the search; the issue's random maze frames, 0.081 against
    0.06, are the same). Patch-normalised presets (newcollege) come out far apart whatever ``a``; the
    1x1 ``openratslam`` templates cannot be novel among 1,000 (every value in [0, 1] is within the
    threshold of one)."""
    H, W = size
    lv = LocalViewCells(cfg, 1)
    x0, x1, y0, y1 = lv.crop_bounds(H, W)
    ty, tx = cfg.template_y_size, cfg.template_x_size
    bx, by = (x1 - x0) // tx, (y1 - y0) // ty
    a = 4 * cfg.vt_match_threshold * (0.5 / cfg.vt_normalisation if cfg.vt_normalisation > 0 else 1.0)
    a = min(a, 1.0)
    cells = 0.5 + a * (torch.rand(n, ty, tx, generator=g) - 0.5)
    img = torch.full((n, H, W), 0.5)
    img[:, y0 : y0 + ty * by, x0 : x0 + tx * bx] = cells.repeat_interleave(by, 1).repeat_interleave(bx, 2)
    return img


def novel_views(lv: LocalViewCells, n: int, size: tuple[int, int], g: torch.Generator) -> torch.Tensor:
    """``n`` preprocessed novel frames ``(n, ty, tx)`` (:func:`novel_images`), in batches."""
    return torch.cat(
        [lv.preprocess(novel_images(lv.config, min(64, n - i), size, g)) for i in range(0, n, 64)]
    )


def write_cpp_input(path: Path, lv: LocalViewCells, count: int, views: torch.Tensor) -> None:
    """The templates ``[0, count)`` of stream 0 and ``views (Q, ty, tx)`` in ``lv_compare``'s format.
    A ``"cw"`` panoramic config is written column-mirrored: OpenRatSLAM's comparison of the mirrored
    images is the ``"cw"`` one, same errors and offsets."""
    c = lv.config
    tm = lv.templates[0, :count]
    if c.vt_panoramic and c.vt_panoramic_column_order == "cw":
        tm, views = tm.flip(-1), views.flip(-1)
    head = (count, c.template_y_size, c.template_x_size, int(c.vt_panoramic), lv.shift, c.vt_step_match)
    with open(path, "wb") as f:
        f.write(b"LVC1")
        f.write(struct.pack("<7i", *head, views.shape[0]))
        f.write(struct.pack("<d", c.vt_match_threshold))
        f.write(tm.double().contiguous().numpy().tobytes())
        f.write(views.double().contiguous().numpy().tobytes())


def build_cpp(workdir: Path) -> Path | None:
    """``lv_compare`` built with ``g++ -O2`` in ``workdir``; ``None`` (with a note) without g++."""
    gxx = shutil.which("g++")
    if gxx is None:
        print("# --cpp: g++ is not available, no C++ reference")
        return None
    exe = workdir / "lv_compare"
    subprocess.run([gxx, "-O2", "-o", str(exe), str(CPP_SOURCE)], check=True)
    return exe


def run_cpp(exe: Path, path: Path, repeats: int = 3) -> list[tuple[int, float, float, float]]:
    """``(id, err, median ms, fastest ms)`` per view of ``lv_compare``'s output (id -1: no template
    passed the pre-filter)."""
    out = subprocess.run([str(exe), str(path), str(repeats)], check=True, capture_output=True, text=True)
    rows = []
    for line in out.stdout.splitlines():
        f = line.split()
        rows.append((int(f[3]), float(f[5]), float(f[9]), float(f[11])))
    return rows


def _timed_matches(lv: LocalViewCells, views: torch.Tensor, device) -> tuple[float, float, list]:
    """Median and fastest ms of ``lv.match`` over the frames ``views (n, ty, tx)`` (each once, after one
    warm-up call) and the results."""
    lv.match(views[:1].to(device))
    times, results = [], []
    for i in range(views.shape[0]):
        v = views[i : i + 1].to(device)
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        r = lv.match(v)
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        results.append((int(r[0][0]), float(r[1][0])))
    times.sort()
    return 1e3 * times[len(times) // 2], 1e3 * times[0], results


def bench_local_view_presets(rows, device, n, g, counts=(1000, 3000), presets=None, cpp=None, workdir=None):
    """Per preset and template count: ``LocalViewCells.match`` on a revisited frame (stored templates
    spread over the store) and on ``n`` novel frames (:func:`novel_views`; the store holds novel frames
    too), with the peak resident-memory increase during the novel-frame searches and, with ``cpp`` (the
    ``lv_compare`` executable), the C++ loop's time on the same data (3 of the frames, 3 times each)
    and whether it found the same template. Appends ``(preset, count, frame, median ms, fastest ms, peak
    MB, C++ median ms, C++ fastest ms, agree)``; the fastest runs are the fair comparison on a shared
    machine."""
    nan = float("nan")
    for preset in presets or PRESET_IMAGE_SIZES:
        cfg = RatSLAMConfig.from_preset(preset)
        size = PRESET_IMAGE_SIZES[preset]
        lv = LocalViewCells(cfg, 1, device=device, capacity=max(counts))
        store = novel_views(lv, max(counts), size, g).to(device)
        frames = novel_views(lv, n, size, g)
        have = 0
        for count in counts:
            for i in range(have, count):
                lv._add(store[i : i + 1], torch.ones(1, dtype=torch.bool, device=device))
            have = count
            picks = torch.linspace(0, count - 1, n).long()
            ms_seen, best_seen, _ = _timed_matches(lv, store[picks].cpu(), device)
            rows.append((preset, count, "revisit", ms_seen, best_seen, nan, nan, nan, ""))
            before = rss_mb()
            reset_peak_rss()
            ms_novel, best_novel, ours = _timed_matches(lv, frames, device)
            peak = rss_mb("VmHWM") - before
            cpp_ms, cpp_best, agree = nan, nan, ""
            if cpp is not None:
                path = Path(workdir) / "lv_input.bin"
                write_cpp_input(path, lv, count, frames[: min(3, n)])
                ref = run_cpp(cpp, path)
                cpp_ms = sorted(r[2] for r in ref)[len(ref) // 2]
                cpp_best = min(r[3] for r in ref)
                thr = cfg.vt_match_threshold
                same = all((r[0] if r[1] <= thr else -1) == o[0] for r, o in zip(ref, ours, strict=False))
                agree = "same" if same else "DIFFERENT"
            matched = sum(o[0] >= 0 for o in ours)
            label = "novel" if not matched else f"novel ({matched}/{n} matched)"
            rows.append((preset, count, label, ms_novel, best_novel, peak, cpp_ms, cpp_best, agree))


def print_local_view_table(rows, backend: str) -> None:
    """The table of :func:`bench_local_view_presets`."""
    print(f"\n# local view per preset, backend {backend}; peak RSS: increase during the novel-frame searches")
    print(
        "| preset | templates | frame | ms/frame (median) | fastest | peak RSS +MB | "
        "C++ loop ms (median) | fastest | C++ / ours (fastest) | C++ result |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")

    def fmt(x: float, spec: str) -> str:
        return "" if x != x else format(x, spec)

    for preset, count, what, ms, best, peak, cpp_ms, cpp_best, agree in rows:
        ratio = "" if cpp_best != cpp_best else f"{cpp_best / best:.1f}x"
        print(
            f"| {preset} | {count:,} | {what} | {ms:.3f} | {best:.3f} | {fmt(peak, '.1f')} | "
            f"{fmt(cpp_ms, '.3f')} | {fmt(cpp_best, '.3f')} | {ratio} | {agree} |"
        )


def bench_experience_map(rows, device, n, g):
    cfg = RatSLAMConfig(exp_loops=20)
    for count in (100, 1000):
        em = ExperienceMap(cfg, 1, device=device, capacity=count + 8, link_capacity=count + 64)
        for i in range(count):  # a long corridor of experiences with a loop closure every 100
            em.integrate_odometry(torch.ones(1), torch.full((1,), 0.01), torch.ones(1))
            pc = torch.tensor([[float(i % 21), float((i // 21) % 21), 0.0]])
            em.update(pc, torch.tensor([i]), torch.zeros(1))
        ms = timeit(
            lambda em=em: em.update(em.exp_pc[:, 0].clone(), torch.tensor([0]), torch.zeros(1)),
            n,
            device=device,
        )
        rows.append(("experience map", f"update+relax x20, {count} exps", 1, ms, 1e3 / ms))


def bench_visual_odometry(rows, device, n, g):
    cfg = RatSLAMConfig.from_preset("virtual_tour")
    for B in (1, 32):
        vo = VisualOdometry(cfg, B, device=device)
        imgs = [_images(g, B, 64, 256, device) for _ in range(2)]
        k = [0]

        def step(vo=vo, imgs=imgs, k=k):
            k[0] ^= 1
            vo.step(imgs[k[0]])

        rows.append(("visual odometry", "virtual_tour 64x256", B, timeit(step, n, device=device), 0))
        rows[-1] = (*rows[-1][:4], B / rows[-1][3] * 1e3)


def bench_full_step(rows, device, n, g):
    cfg = RatSLAMConfig(
        template_x_size=60,
        template_y_size=10,
        vt_shift_match=5,
        vt_step_match=1,
        vt_match_threshold=0.03,
        exp_loops=10,
    )
    for B, count in ((1, 1000), (32, 200)):
        slam = RatSLAM(cfg, batch_size=(B,), device=device)
        fill_templates(slam.local_view, count, g)
        # the pose cells need an association per template
        slam.pose_cells._grow_vt(count)
        slam.pose_cells.num_vt[:] = count
        frames = [_images(g, B, 120, 160, device) for _ in range(8)]
        k = [0]

        def step(slam=slam, frames=frames, k=k):
            k[0] = (k[0] + 1) % len(frames)
            slam.step(frames[k[0]], vtrans=0.1, vrot=0.02, dt=0.1)

        ms = timeit(step, n, device=device)
        rows.append(("full RatSLAM.step", f"21x21x36, {count} templates/stream", B, ms, B / ms * 1e3))


def transform_rate(
    batch_size: int, seconds: float = 3.0, with_transform: bool = True, seed: int = 0
) -> float:
    """Aggregate env (+ RatSLAMTransform) steps per second on the Tolman maze, ``frames_per_step=8``,
    random actions, after a pre-map (``torchrl_ratslam.transforms.premap``); ``step_and_maybe_reset``
    loop, so episode ends (resets are teleports for the transform) are included."""
    from torchrl.envs import TransformedEnv

    from torchrl_ratslam.envs import BatchedMazeEnv
    from torchrl_ratslam.transforms import RatSLAMTransform, premap

    env = BatchedMazeEnv(batch_size=batch_size, layout="tolman", frames_per_step=8, seed=seed)
    if with_transform:
        env = TransformedEnv(env, RatSLAMTransform("maze"))
        premap(env, progress=False)
    td = env.reset()
    g = torch.Generator().manual_seed(seed)

    def step(td):
        td["action"] = torch.randint(0, 4, (batch_size,), generator=g)
        return env.step_and_maybe_reset(td)[1]

    td = step(td)  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        td = step(td)
        n += 1
    return n * batch_size / (time.perf_counter() - t0)


def bench_transform(rows, seconds: float, batch_sizes=(1, 30)) -> None:
    for B in batch_sizes:
        for name, with_t in (("env only", False), ("env + transform", True)):
            rate = transform_rate(B, seconds, with_transform=with_t)
            rows.append((name, "Tolman F=8, random actions", B, 1e3 * B / rate, rate))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: leave torch's default)")
    ap.add_argument("--n", type=int, default=60, help="timed calls per row")
    ap.add_argument("--transform", action="store_true", help="also time env + RatSLAMTransform")
    ap.add_argument("--only-transform", action="store_true", help="time env + RatSLAMTransform only")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds per transform row")
    ap.add_argument("--only-local-view", action="store_true", help="the per-preset local-view table only")
    ap.add_argument("--large", action="store_true", help="local-view table: also 10,000 templates")
    ap.add_argument("--cpp", action="store_true", help="local-view table: the C++ loop (needs g++)")
    ap.add_argument("--presets", nargs="*", default=None, help="local-view table: these presets only")
    ap.add_argument("--novel", type=int, default=9, help="local-view table: novel frames per row")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    rows: list[tuple] = []
    lv_rows: list[tuple] = []
    if not args.only_transform and not args.only_local_view:
        bench_pose_cells(rows, args.device, args.n)
        bench_local_view(rows, args.device, args.n, g)
        bench_experience_map(rows, args.device, args.n, g)
        bench_visual_odometry(rows, args.device, args.n, g)
        bench_full_step(rows, args.device, max(10, args.n // 2), g)
    if not args.only_transform:
        counts = (1000, 3000, 10000) if args.large else (1000, 3000)
        with tempfile.TemporaryDirectory() as workdir:
            cpp = build_cpp(Path(workdir)) if args.cpp else None
            bench_local_view_presets(lv_rows, args.device, args.novel, g, counts, args.presets, cpp, workdir)
    if args.transform or args.only_transform:
        bench_transform(rows, args.seconds)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, device {args.device}, "
        f"threads {torch.get_num_threads()}"
    )
    if rows:
        print(f"| {'module':<18} | {'case':<36} | {'B':>3} | {'ms/call':>8} | {'frames/s':>9} |")
        print(f"|{'-' * 20}|{'-' * 38}|{'-' * 5}|{'-' * 10}|{'-' * 11}|")
        for mod, case, B, ms, fps in rows:
            print(f"| {mod:<18} | {case:<36} | {B:>3} | {ms:>8.3f} | {fps:>9.0f} |")
    if lv_rows:
        backend = LocalViewCells(RatSLAMConfig(), 1, device=args.device).backend
        print_local_view_table(lv_rows, backend)


if __name__ == "__main__":
    main()
