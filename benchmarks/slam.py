"""Benchmark the single-agent SLAM (agents/) on simulated datasets: accuracy and speed.

    MUJOCO_GL=egl NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/slam.py --json out/slam.json
    ... --cases office_desk,hall_fast --priors imu,constant_velocity --depths simulated,oracle

Datasets (rendered once with ``cgsim dataset`` into ``--cache``, default /tmp/cgsim_slam_bench;
160x120, 10 Hz, seed 0, noisy IMU):
  office_desk   office, desk-sweep, 8 s         targets: ATE <= 3 cm, PSNR >= 24 dB
  hall_slow     hall, slow-straight, 10 s       ATE <= 5 cm
  hall_fast     hall, fast-straight, 10 s       ATE <= 5 cm
  hall_square   hall, square, 10 s              ATE <= 30 cm
  apt_tour      apartment, room-tour, 20 s, agent_0 of 2 (the demo mission's motion; no target)

Every (case, prior, depth) runs ``agents.runner.run_slam`` in its own subprocess (so
``peak_rss_mib`` is that run's), without the rerun recording unless ``--record``.
Columns: ATE-RMSE (SE(3)-aligned) and Sim(3)-aligned [cm] with the Sim(3) scale, PSNR of the
final map at the keyframes, keyframes, Gaussians, ``fps`` (frames / wall s of the whole agent),
``fps_cpu`` (frames / process CPU s: comparable across machine load), tracking frames per
CPU s, mapping CPU ms per keyframe, peak RSS. ``uptime`` load is recorded: the VM is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CASES = {
    "office_desk": dict(scene="office", profile="desk-sweep", seconds=8, agents=1, target_ate_m=0.03,
                        target_psnr_db=24.0),
    "hall_slow": dict(scene="hall", profile="slow-straight", seconds=10, agents=1, target_ate_m=0.05),
    "hall_fast": dict(scene="hall", profile="fast-straight", seconds=10, agents=1, target_ate_m=0.05),
    "hall_square": dict(scene="hall", profile="square", seconds=10, agents=1, target_ate_m=0.30),
    "apt_tour": dict(scene="apartment", profile="room-tour", seconds=20, agents=2, target_ate_m=None),
}

_RUN = r"""
import json, sys, time
sys.path.insert(0, {root!r})
from agents.config import SlamConfig
from agents.runner import run_slam
cfg = SlamConfig.from_dict(json.loads({cfg!r}))
c0 = time.process_time()
m = run_slam({ds!r}, {out!r}, cfg, depth_model={depth!r}, motion_prior={prior!r}, progress=False,
             record={record!r}, max_frames={max_frames!r}, stream_rate={stream_rate!r})
m["process_cpu_s"] = time.process_time() - c0
print("@@METRICS@@" + json.dumps(m, default=float))
"""


def build_dataset(name: str, cache: Path) -> Path:
    spec = CASES[name]
    root = cache / name
    agent = root / "agent_0"
    if (agent / "rgb.txt").exists():
        return agent
    cmd = [sys.executable, "-m", "cgsim.cli.main", "dataset", "--scene", spec["scene"], "--agents",
           str(spec["agents"]), "--profile", spec["profile"], "--seconds", str(spec["seconds"]),
           "--out", str(root), "--quiet"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    print("building", name, ":", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env=env)
    return agent


def load_overrides(config: str | None, depth_seed: int | None) -> dict:
    """SlamConfig overrides from a YAML file (or none), with ``depth.seed`` set when given."""
    cfg: dict = {}
    if config:
        import yaml

        cfg = yaml.safe_load(Path(config).read_text()) or {}
    if depth_seed is not None:
        cfg = {**cfg, "depth": {**(cfg.get("depth") or {}), "seed": depth_seed}}
    return cfg


def run_case(ds: Path, out: Path, prior: str, depth: str, cfg: dict, record: bool,
             max_frames: int | None, stream_rate: float | None = None) -> dict:
    code = _RUN.format(root=str(ROOT), cfg=json.dumps(cfg), ds=str(ds), out=str(out), depth=depth,
                       prior=prior, record=record, max_frames=max_frames, stream_rate=stream_rate)
    env = {**os.environ, "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS", "1")}
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    for line in p.stdout.splitlines():
        if line.startswith("@@METRICS@@"):
            return json.loads(line[len("@@METRICS@@"):])
    raise RuntimeError(f"run failed ({ds}, {prior}, {depth}):\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:  # pragma: no cover
        return float("nan")


def _imu_scale(m: dict) -> str:
    """metrics.json ``imu_scale`` as 'scale +- std' (what the IMU says the Sim(3) scale should be)."""
    r = m.get("imu_scale")
    if not r or "scale" not in r:
        return "-"
    return f"{r['scale']:.3f} +- {r['std']:.3f}"


def fmt_table(rows: list[dict]) -> str:
    head = ("| case | prior | depth | ATE SE3 cm | ATE Sim3 cm | scale | IMU scale | PSNR dB | KF | Gaussians | "
            "fps | fps (CPU) | track fps (CPU) | map ms/KF (CPU) | RSS MiB | target |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        m = r["metrics"]
        tgt = CASES[r["case"]]
        ok = []
        if tgt.get("target_ate_m") is not None:
            ok.append(m["ate_rmse_m"] <= tgt["target_ate_m"])
        if tgt.get("target_psnr_db") is not None:
            ok.append(m["psnr_db"] >= tgt["target_psnr_db"])
        verdict = "-" if not ok else ("pass" if all(ok) else "FAIL")
        lines.append(
            f"| {r['case']} | {r['prior']} | {r['depth']} | {100 * m['ate_rmse_m']:.2f} | "
            f"{100 * m['ate_rmse_sim3_m']:.2f} | {m.get('sim3_scale', float('nan')):.3f} | {_imu_scale(m)} | "
            f"{m['psnr_db']:.1f} | "
            f"{m['keyframes']} | {m['gaussians']} | {m['fps']:.1f} | {m['fps_cpu']:.1f} | "
            f"{m['tracking_fps_cpu']:.0f} | {m['mapping_cpu_ms_per_keyframe']:.0f} | {m['peak_rss_mib']:.0f} | "
            f"{verdict} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default="/tmp/cgsim_slam_bench", help="dataset cache folder")
    ap.add_argument("--out", default=None, help="run outputs (default: <cache>/runs)")
    ap.add_argument("--cases", default="office_desk,hall_slow,hall_fast,hall_square")
    ap.add_argument("--priors", default="imu,constant_velocity")
    ap.add_argument("--depths", default="simulated,oracle")
    ap.add_argument("--config", default=None, help="SlamConfig YAML applied to every run")
    ap.add_argument("--depth-seed", type=int, default=None,
                    help="seed of the simulated depth model's errors (depth.seed; default: the config's, 0)")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--record", action="store_true", help="also write recording.rrd")
    ap.add_argument("--stream-rate", type=float, default=None,
                    help="feed frames at R x their recorded rate (1 = live 10 Hz; default: as fast as possible)")
    ap.add_argument("--json", default=None, help="write all rows (full metrics) here")
    args = ap.parse_args(argv)

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    out_root = Path(args.out) if args.out else cache / "runs"
    cfg = load_overrides(args.config, args.depth_seed)
    rows = []
    for case in args.cases.split(","):
        ds = build_dataset(case, cache)
        for prior in args.priors.split(","):
            for depth in args.depths.split(","):
                t0, load0 = time.time(), _load()
                tag = f"{case}_{prior}_{depth}" + (f"_seed{args.depth_seed}" if args.depth_seed is not None else "")
                m = run_case(ds, out_root / tag, prior, depth, cfg, args.record, args.max_frames, args.stream_rate)
                seed = (cfg.get("depth") or {}).get("seed", 0) if depth == "simulated" else None
                row = dict(case=case, prior=prior, depth=depth, depth_seed=seed,
                           load_before=load0, load_after=_load(),
                           wall_s=time.time() - t0, metrics=m)
                rows.append(row)
                print(f"{case:12s} {prior:17s} {depth:9s} ATE {100 * m['ate_rmse_m']:6.2f} cm  "
                      f"sim3 {100 * m['ate_rmse_sim3_m']:6.2f} cm  PSNR {m['psnr_db']:5.1f}  "
                      f"fps {m['fps']:5.2f}  fps_cpu {m['fps_cpu']:5.2f}  load {load0:.1f}"
                      + (f"  late {m['stream']['frames_late']} (max {m['stream']['max_lag_s']:.2f} s)"
                         if m.get("stream") else ""), flush=True)
    print()
    print(fmt_table(rows))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "argv": sys.argv[1:]}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
