"""RatSLAM core speed: per-frame time of the full step and of each module.

Prints a table. Usage::

    python benchmarks/bench_ratslam.py            # CPU, 1 thread
    python benchmarks/bench_ratslam.py --device cuda --threads 0

Rows: pose cells for presets irat (11x11x36), openratslam (21x21x36), virtual_tour (80x80x35) at B = 1 and
B = 32; local view matching with 1,000 and 3,000 stored 60x10 templates (+-5 shifts); experience map
update with relaxation; visual odometry; and the full ``RatSLAM.step`` (B = 1 with 1,000 templates,
B = 32 with 200 templates per stream, 21x21x36). With ``--transform`` (or ``--only-transform``) it also
times :func:`bench_transform`: env + ``RatSLAMTransform("maze")`` steps per second on the Tolman maze
(F = 8 frames per step, random actions, after a pre-map) at B = 1 and B = 30, next to the bare env.
"""

from __future__ import annotations

import argparse
import platform
import time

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
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    rows: list[tuple] = []
    if not args.only_transform:
        bench_pose_cells(rows, args.device, args.n)
        bench_local_view(rows, args.device, args.n, g)
        bench_experience_map(rows, args.device, args.n, g)
        bench_visual_odometry(rows, args.device, args.n, g)
        bench_full_step(rows, args.device, max(10, args.n // 2), g)
    if args.transform or args.only_transform:
        bench_transform(rows, args.seconds)
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, device {args.device}, "
        f"threads {torch.get_num_threads()}"
    )
    print(f"| {'module':<18} | {'case':<36} | {'B':>3} | {'ms/call':>8} | {'frames/s':>9} |")
    print(f"|{'-' * 20}|{'-' * 38}|{'-' * 5}|{'-' * 10}|{'-' * 11}|")
    for mod, case, B, ms, fps in rows:
        print(f"| {mod:<18} | {case:<36} | {B:>3} | {ms:>8.3f} | {fps:>9.0f} |")


if __name__ == "__main__":
    main()
