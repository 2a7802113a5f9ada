"""Benchmark the Gaussian rasterizer backends on a room-like map.

    python benchmarks/rasterizer.py --json out/raster.json [--quick] [--repeats 21] [--threads 1]

Scene: a 4 x 5 x 2.6 m room; Gaussians on the walls, floor, ceiling and the faces of
three boxes (uniform by area), scales 1-3 cm per axis, random rotations and colours,
opacity logits ~ N(1, 1.5); the camera stands inside and looks at a wall corner.

Columns (milliseconds, median over --repeats after two warm-up calls):
  forward_ms        render without autograd;
  pose_backward_ms  render + pose-only backward (tracking step), *including* the forward;
  full_backward_ms  render + backward to every Gaussian parameter and the pose, incl. fwd.
The loss is L1 colour + 0.1 L1 depth against a fixed random target. ``peak_mib`` is the
process peak RSS (``resource.getrusage(...).ru_maxrss``) after the row; it only grows, so
rows run smallest first and numba before torch; ``rss_growth_mib`` is that row's increase.
Alpha evaluations/s counts the forward kernel's evaluations of ``d^T conic d``.
``forward_cpu_ms`` / ``pose_backward_cpu_ms`` / ``full_backward_cpu_ms`` (also in
``cpu_ms``) are the process CPU time (all threads) per call, the load-independent cost;
``loadavg_1min`` is the load average when the row finished and ``loadavg_start`` when it
began (the machine is shared). Rows named ``numba-frustum`` render a map of N Gaussians
of which only the ones of the plain ``n_in_view``-map are in front of the camera (the
rest are behind it, beside it or beyond ``far``): they should cost about as much as that
map. The torch reference runs only where it fits in time/memory (10k at 160x120 and,
unless --quick, 30k at 160x120). ``--agent-run DIR --calib YAML`` adds ``numba-agentmap``
rows: the final map of a SLAM run (DIR/map.ply) rendered at its keyframe poses
(DIR/keyframes.txt, cycled) with the dataset's intrinsics -- the agent's real workload
(close-range maps composite 30-40 Gaussians per pixel, far more than the room scene).
``--threads`` sets the numba thread count (default:
rasterize's own, 1 on <= 2 CPUs); ``--torch-threads`` torch's intra-op threads (default 1,
as the SLAM agents set it: torch's OpenMP threads made the loss/backward glue 3x dearer
on the shared 2-core VM).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cgsim.splat import rasterize as R  # noqa: E402


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _quat_random(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def room_scene(n: int, seed: int = 0):
    """Gaussians on the surfaces of a furnished room; returns (gmap, T_world_cam)."""
    rng = np.random.default_rng(seed)
    L, Wd, Hh = 4.0, 5.0, 2.6
    # Each rectangle: origin, edge u, edge v.
    rects = [
        ((0, 0, 0), (L, 0, 0), (0, Wd, 0)),        # floor
        ((0, 0, Hh), (L, 0, 0), (0, Wd, 0)),       # ceiling
        ((0, 0, 0), (L, 0, 0), (0, 0, Hh)),        # wall y=0
        ((0, Wd, 0), (L, 0, 0), (0, 0, Hh)),       # wall y=5
        ((0, 0, 0), (0, Wd, 0), (0, 0, Hh)),       # wall x=0
        ((L, 0, 0), (0, Wd, 0), (0, 0, Hh)),       # wall x=4
    ]
    for (bx, by, sx, sy, sz) in [(2.8, 3.6, 0.8, 0.6, 0.75), (1.0, 4.2, 1.2, 0.5, 0.9),
                                 (3.3, 1.5, 0.5, 0.5, 1.2)]:
        rects += [((bx, by, sz), (sx, 0, 0), (0, sy, 0)),
                  ((bx, by, 0), (sx, 0, 0), (0, 0, sz)), ((bx, by + sy, 0), (sx, 0, 0), (0, 0, sz)),
                  ((bx, by, 0), (0, sy, 0), (0, 0, sz)), ((bx + sx, by, 0), (0, sy, 0), (0, 0, sz))]
    o = np.array([r[0] for r in rects], float)
    eu = np.array([r[1] for r in rects], float)
    ev = np.array([r[2] for r in rects], float)
    area = np.linalg.norm(np.cross(eu, ev), axis=1)
    k = rng.choice(len(rects), size=n, p=area / area.sum())
    a, b = rng.random((n, 1)), rng.random((n, 1))
    means = o[k] + a * eu[k] + b * ev[k]
    gmap = SimpleNamespace(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(_quat_random(rng, n), dtype=torch.float32),
        log_scales=torch.tensor(np.log(rng.uniform(0.01, 0.03, size=(n, 3))), dtype=torch.float32),
        opacity_logits=torch.tensor(rng.normal(1.0, 1.5, size=n), dtype=torch.float32),
        colors=torch.tensor(rng.random((n, 3)), dtype=torch.float32))
    # Camera at (1.6, 2.0, 1.4) looking at the corner (4, 5, 1.1); OpenCV axes.
    eye, target = np.array([1.6, 2.0, 1.4]), np.array([4.0, 5.0, 1.1])
    zc = (target - eye) / np.linalg.norm(target - eye)
    xc = np.cross(zc, [0, 0, 1.0]); xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, :3] = np.stack([xc, yc, zc], 1)
    T[:3, 3] = eye
    return gmap, T


def intrinsics(width: int, height: int, fovy_deg: float = 60.0) -> np.ndarray:
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def frustum_scene(n_total: int, n_view: int, seed: int = 0):
    """The room map of ``n_view`` Gaussians plus ``n_total - n_view`` out of view: copies
    of room Gaussians moved behind the camera, 30 m to its side, or 150 m ahead."""
    gmap, T = room_scene(n_view, seed)
    extra = n_total - n_view
    if extra <= 0:
        return gmap, T
    other, _ = room_scene(extra, seed + 1)
    R_wc = T[:3, :3]
    rng = np.random.default_rng(seed + 2)
    which = rng.integers(0, 3, extra)
    # Offsets in the camera frame: 6 m back, 30 m to the side, 150 m ahead (far = 100 m).
    offs = np.stack([R_wc @ [0, 0, -6.0], R_wc @ [30.0, 0, 3.0], R_wc @ [0, 0, 150.0]])
    m = other.means.numpy().astype(np.float64) + offs[which]
    other.means = torch.tensor(m, dtype=torch.float32)
    for k in ("means", "quats", "log_scales", "opacity_logits", "colors"):
        setattr(gmap, k, torch.cat([getattr(gmap, k), getattr(other, k)]))
    return gmap, T


def _median_ms(fn, repeats: int) -> tuple[float, float, float]:
    """(median wall ms, wall spread ms, median process CPU ms) after two warm-up calls."""
    fn()  # warm-up (and JIT / cache load)
    fn()
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
        cs.append((time.process_time() - c0) * 1e3)
    return statistics.median(ts), (max(ts) - min(ts)), statistics.median(cs)


def agent_scene(run_dir: Path, calib: Path):
    """(map, [T_world_cam], K, width, height) of a SLAM run's final map and keyframe poses."""
    import yaml
    from scipy.spatial.transform import Rotation

    from cgsim.splat.gaussian_map import GaussianMap

    gmap = GaussianMap.from_ply(run_dir / "map.ply")
    for p in gmap.parameters().values():
        p.requires_grad_(False)
    poses = []
    for r in np.atleast_2d(np.loadtxt(run_dir / "keyframes.txt")):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(r[4:8]).as_matrix()  # TUM: tx ty tz qx qy qz qw
        T[:3, 3] = r[1:4]
        poses.append(T)
    c = yaml.safe_load(calib.read_text())
    return gmap, poses, np.array(c["K"], dtype=np.float64), int(c["width"]), int(c["height"])


def bench_row(backend: str, width: int, height: int, n: int, repeats: int,
              n_view: int | None = None, agent: tuple | None = None) -> dict:
    load0 = os.getloadavg()[0]
    if agent is not None:
        gmap, poses, K, width, height = agent
        n = len(gmap)
        cyc = {"i": 0}

        def next_T():
            cyc["i"] += 1
            return poses[cyc["i"] % len(poses)]
    else:
        gmap, T = room_scene(n) if n_view is None else frustum_scene(n, n_view)
        K = intrinsics(width, height)

        def next_T():
            return T
    rng = np.random.default_rng(1)
    target = torch.tensor(rng.random((height, width, 3)), dtype=torch.float32)
    tdepth = torch.tensor(rng.uniform(1, 4, (height, width)), dtype=torch.float32)
    rss0 = _rss_mib()
    info = {}

    def fwd():
        with torch.no_grad():
            out = R.render(gmap, next_T(), K, width, height, backend=backend.split("-")[0])
        info["evals"] = out.n_alpha_evals
        info["visible"] = int(out.visible.sum())

    def loss_of(out):
        return (out.color - target).abs().mean() + 0.1 * (out.depth - tdepth).abs().mean()

    def pose():
        xi = torch.zeros(6, requires_grad=True)
        out = R.render(gmap, next_T(), K, width, height, backend=backend.split("-")[0], pose_delta=xi,
                       pose_only=True)
        loss_of(out).backward()

    params = [gmap.means, gmap.quats, gmap.log_scales, gmap.opacity_logits, gmap.colors]

    def full():
        for p in params:
            p.requires_grad_(True)
            p.grad = None
        xi = torch.zeros(6, requires_grad=True)
        out = R.render(gmap, next_T(), K, width, height, backend=backend.split("-")[0], pose_delta=xi)
        loss_of(out).backward()
        for p in params:
            p.requires_grad_(False)

    f_ms, f_spread, f_cpu = _median_ms(fwd, repeats)
    p_ms, p_spread, p_cpu = _median_ms(pose, repeats)
    b_ms, b_spread, b_cpu = _median_ms(full, repeats)
    rss1 = _rss_mib()
    evals = info["evals"]
    return dict(backend=backend, width=width, height=height, n_gaussians=n,
                forward_ms=round(f_ms, 2), pose_backward_ms=round(p_ms, 2),
                full_backward_ms=round(b_ms, 2), peak_mib=round(rss1, 1),
                forward_cpu_ms=round(f_cpu, 2), pose_backward_cpu_ms=round(p_cpu, 2),
                full_backward_cpu_ms=round(b_cpu, 2), n_in_view=n if n_view is None else n_view,
                rss_growth_mib=round(rss1 - rss0, 1),
                spread_ms=dict(forward=round(f_spread, 2), pose=round(p_spread, 2), full=round(b_spread, 2)),
                cpu_ms=dict(forward=round(f_cpu, 2), pose=round(p_cpu, 2), full=round(b_cpu, 2)),
                loadavg_1min=round(os.getloadavg()[0], 2), loadavg_start=round(load0, 2),
                n_visible=info["visible"], alpha_evals_fwd=evals,
                alpha_evals_per_s=(round(evals / (f_ms * 1e-3)) if evals > 0 else None),
                repeats=repeats)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, help="write the rows as a JSON list here")
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--no-torch", action="store_true", help="skip the torch reference")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: rasterize's)")
    ap.add_argument("--agent-run", type=Path, default=None,
                    help="a SLAM run folder (map.ply, keyframes.txt): add rows rendering its map")
    ap.add_argument("--calib", type=Path, default=None, help="the run's dataset calib.yaml (K, width, height)")
    ap.add_argument("--only-agent", action="store_true", help="with --agent-run: skip the room-scene rows")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch.set_num_threads (default 1, as the SLAM agents; 0 keeps torch's)")
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    if args.threads is not None:
        from cgsim.splat import raster_numba
        raster_numba.set_threads(args.threads)
    repeats = args.repeats or (5 if args.quick else 21)
    sizes = [(160, 120)] if args.quick else [(160, 120), (320, 240)]
    counts = [10_000, 30_000] if args.quick else [10_000, 30_000, 100_000]
    t0 = time.perf_counter()
    R.warmup()
    print(f"numba warm-up (compile or cache load): {time.perf_counter() - t0:.1f} s")
    jobs = [("numba", w, h, n, None) for (w, h) in sizes for n in counts]
    jobs += [("numba-frustum", 160, 120, 100_000, 20_000), ("numba", 160, 120, 20_000, None)]
    agent = None
    if args.agent_run is not None:
        if args.calib is None:
            ap.error("--agent-run needs --calib (the dataset's calib.yaml)")
        agent = agent_scene(args.agent_run, args.calib)
        jobs = [] if args.only_agent else jobs
        jobs.append(("numba-agentmap", agent[3], agent[4], len(agent[0]), None))
    if not args.no_torch and not args.only_agent:
        jobs += [("torch", 160, 120, 10_000, None)] + ([] if args.quick else [("torch", 160, 120, 30_000, None)])
    rows = []
    hdr = (f"{'backend':13} {'size':>8} {'N':>7} {'vis':>6} {'fwd ms':>8} {'fwd+pose':>9} "
           f"{'fwd+full':>9} {'cpu f/p/full ms':>17} {'Malpha/s':>9} {'peakMiB':>8} {'load':>5}")
    print(hdr)
    for backend, w, h, n, nv in jobs:
        row = bench_row(backend, w, h, n, repeats if backend.startswith("numba") else max(2, repeats // 7),
                        n_view=nv, agent=agent if backend == "numba-agentmap" else None)
        if backend == "numba-agentmap":
            row["agent_run"] = str(args.agent_run)
        rows.append(row)
        rate = row["alpha_evals_per_s"]
        c = row["cpu_ms"]
        print(f"{backend:13} {w:>4}x{h:<3} {n:>7} {row['n_visible']:>6} {row['forward_ms']:>8.1f} "
              f"{row['pose_backward_ms']:>9.1f} {row['full_backward_ms']:>9.1f} "
              f"{c['forward']:>5.0f}/{c['pose']:>5.0f}/{c['full']:>5.0f} "
              f"{(rate / 1e6 if rate else float('nan')):>9.1f} {row['peak_mib']:>8.0f} "
              f"{row['loadavg_1min']:>5.1f}", flush=True)
    for w, h, n in {(r["width"], r["height"], r["n_gaussians"]) for r in rows if r["backend"] == "torch"}:
        nb = next(r for r in rows if r["backend"] == "numba" and (r["width"], r["height"], r["n_gaussians"]) == (w, h, n))
        tr = next(r for r in rows if r["backend"] == "torch" and (r["width"], r["height"], r["n_gaussians"]) == (w, h, n))
        print(f"speed-up numba vs torch at {w}x{h}, {n}: fwd {tr['forward_ms'] / nb['forward_ms']:.1f}x, "
              f"fwd+full {tr['full_backward_ms'] / nb['full_backward_ms']:.1f}x (wall); CPU time: fwd "
              f"{tr['forward_cpu_ms'] / nb['forward_cpu_ms']:.1f}x, fwd+pose "
              f"{tr['pose_backward_cpu_ms'] / nb['pose_backward_cpu_ms']:.1f}x, fwd+full "
              f"{tr['full_backward_cpu_ms'] / nb['full_backward_cpu_ms']:.1f}x")
    fr = [r for r in rows if r["backend"] == "numba-frustum"]
    for r in fr:
        ref = next((q for q in rows if q["backend"] == "numba" and q["n_gaussians"] == r["n_in_view"]
                    and (q["width"], q["height"]) == (r["width"], r["height"])), None)
        if ref:
            print(f"frustum: {r['n_gaussians']} with {r['n_in_view']} in view costs "
                  f"{r['pose_backward_cpu_ms'] / ref['pose_backward_cpu_ms']:.2f}x the CPU of the "
                  f"{ref['n_gaussians']} map (fwd+pose)")
    meta = dict(seed=0, python=platform.python_version(), torch=torch.__version__,
                numpy=np.__version__, machine=platform.machine(), cpus=os.cpu_count(),
                torch_threads=torch.get_num_threads(),
                malloc_env={k: os.environ[k] for k in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_")
                            if k in os.environ})
    try:
        import numba
        from cgsim.splat import raster_numba
        meta.update(numba=numba.__version__, numba_pool_threads=numba.config.NUMBA_NUM_THREADS,
                    numba_threads=numba.get_num_threads(),
                    raster_threads=(raster_numba._threads_override or raster_numba.default_threads()),
                    threading_layer=numba.threading_layer())
    except Exception:  # pragma: no cover - the layer is only known after a parallel call
        pass
    for r in rows:
        r["meta"] = meta
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
