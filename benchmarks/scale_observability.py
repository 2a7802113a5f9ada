"""How well could any estimator know the metric scale of the SLAM benchmark's missions?

    MUJOCO_GL=egl .venv/bin/python benchmarks/scale_observability.py --json benchmarks/results/scale_observability.json
    ... --runs /tmp/s14/runs_kf      # also compare with benchmark runs (benchmarks/slam.py --out)

For each case of benchmarks/slam.py (the same datasets, rendered into ``--cache`` if missing):

- ``ATE/1%``: the SE(3) ATE a run that is perfect but 1 % off in scale scores (cgsim.eval.scale_error_ate);
  ``allowed``: the scale error the case's ATE target leaves when nothing else is wrong.
- Depth: the std of the ``simulated`` depth model's scale error averaged over ``--keyframes``
  calls (or each run's keyframe count): analytic (AR(1) of the per-frame scale,
  cgsim.eval.depth_scale_std) and by Monte Carlo over ``--trials`` seeds of the model itself
  (adds the mean of its distortion field); and the run-mean the model actually drew on seeds
  ``--seeds`` (the scale a depth-only estimator cannot beat on that seed).
- IMU: the Cramér-Rao bound on the scale along the track, vertically and jointly
  (cgsim.eval.imu_scale_crlb) with the dataset's IMU noise, vision 3 mm per frame; once with the
  tilt known from the gyro only (a bound only for estimators that take no rotation from vision),
  once with a visual tilt measurement of 0.1 deg per frame, white (as informative as vision's
  relative rotation at that accuracy: the bound of a tightly coupled VIO tracking that well).
- Fused along-track bound (depth Monte Carlo with each IMU case) and the best pass rate it
  allows: P(|scale error| < allowed).

Prints tables, writes JSON. docs/slam.md "Session 14" and docs/metrics.md "Scale observability"
read the numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slam import CASES, build_dataset  # noqa: E402  (benchmarks/slam.py: the same datasets)

from cgsim.datasets.calib import read_calib  # noqa: E402
from cgsim.datasets.tum import read_tum_trajectory  # noqa: E402
from cgsim.eval.scale_observability import ate_per_scale_error, depth_scale_std, imu_scale_crlb  # noqa: E402
from cgsim.models.depth import SimulatedDepth, SimulatedDepthParams  # noqa: E402

VISION_SIGMA_M = 0.003
VISION_TILT_RAD = math.radians(0.1)


def depth_run_means(seeds, n_calls: int) -> list[float]:
    """The simulated model's per-call log-scale error (median over a flat 160x120 view, so the
    distortion field's mean is in it), averaged over ``n_calls`` calls, for each seed."""
    gt = np.full((120, 160), 3.0, np.float32)
    rgb = np.zeros((120, 160, 3), np.uint8)
    K = np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    out = []
    for s in seeds:
        m = SimulatedDepth(seed=int(s))
        logs = [float(np.median(np.log(m.estimate(rgb, K, gt_depth=gt).depth / gt))) for _ in range(n_calls)]
        out.append(float(np.mean(logs)))
    return out


def p_within(allowed: float, std: float) -> float:
    return float(math.erf(allowed / (std * math.sqrt(2.0)))) if std > 0 else 1.0


def run_keyframes(runs: Path | None, case: str, seed: int) -> dict | None:
    if runs is None:
        return None
    f = runs / f"{case}_imu_simulated_seed{seed}" / "metrics.json"
    if not f.exists():
        return None
    m = json.loads(f.read_text())
    return {"keyframes": int(m["keyframes"]), "sim3_scale": float(m["sim3_scale"]),
            "ate_rmse_m": float(m["ate_rmse_m"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/cgsim_slam_bench"))
    ap.add_argument("--cases", default="office_desk,hall_slow,hall_fast,hall_square")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--keyframes", type=int, default=None,
                    help="depth calls per run (default: each run's keyframes with --runs, else 40 %% of the frames)")
    ap.add_argument("--runs", type=Path, default=None, help="benchmarks/slam.py --out folder to compare with")
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    p = SimulatedDepthParams()
    rows = []
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        if case not in CASES:
            raise SystemExit(f"unknown case {case!r}: choose from {sorted(CASES)}")
        ds = build_dataset(case, args.cache)
        t, T = read_tum_trajectory(ds / "groundtruth.txt")
        noise = read_calib(ds / "calib.yaml").imu_noise
        target = CASES[case]["target_ate_m"]
        per1 = ate_per_scale_error(T) * 0.01
        allowed = (target / per1 * 0.01) if target else float("nan")
        runs = {s: run_keyframes(args.runs, case, s) for s in seeds}
        n_kf = args.keyframes or next((r["keyframes"] for r in runs.values() if r), None) or max(int(0.4 * len(t)), 1)
        analytic = depth_scale_std(n_kf, p.scale_sigma, p.scale_correlation)
        mc = float(np.std(depth_run_means(range(1000, 1000 + args.trials), n_kf)))
        drawn = {s: depth_run_means([s], (runs[s] or {}).get("keyframes", n_kf))[0] for s in seeds}
        kw = dict(accel_noise_density=noise.accel_noise_density, gyro_noise_density=noise.gyro_noise_density,
                  accel_random_walk=noise.accel_random_walk, vision_sigma_m=VISION_SIGMA_M)
        gyro = imu_scale_crlb(t, T[:, :3, 3], **kw)
        tilt = imu_scale_crlb(t, T[:, :3, 3], vision_tilt_sigma_rad=VISION_TILT_RAD, **kw)
        fused_gyro = 1.0 / math.sqrt(1.0 / mc ** 2 + 1.0 / gyro.along ** 2)
        fused_tilt = 1.0 / math.sqrt(1.0 / mc ** 2 + 1.0 / tilt.along ** 2)
        row = {
            "case": case, "frames": len(t), "duration_s": float(t[-1] - t[0]), "target_ate_m": target,
            "ate_per_1pct_scale_m": per1, "allowed_scale_error": allowed, "depth_calls": n_kf,
            "depth_std_analytic": analytic, "depth_std_monte_carlo": mc, "trials": args.trials,
            "imu_gyro_tilt": gyro.as_dict(), "imu_visual_tilt": tilt.as_dict(),
            "fused_along_gyro_tilt": fused_gyro, "fused_along_visual_tilt": fused_tilt,
            "pass_rate_bound": {"depth_only": p_within(allowed, mc), "depth_and_imu_gyro_tilt": p_within(allowed, fused_gyro),
                                "depth_and_imu_visual_tilt": p_within(allowed, fused_tilt)},
            "seeds": {str(s): {"depth_run_mean_log_error": drawn[s],
                               "depth_limited_sim3_scale": float(np.exp(-drawn[s])),
                               "depth_limited_ate_m": abs(drawn[s]) * per1 / 0.01,
                               "run": runs[s]} for s in seeds},
        }
        rows.append(row)
    print("\n| case | ATE per 1 % scale | scale error the target allows | depth calls | depth std (AR(1) / Monte Carlo) "
          "| IMU along: gyro tilt / +visual tilt | IMU vertical | fused along: gyro / visual tilt "
          "| best pass rate: depth / +IMU gyro / +IMU visual tilt |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        pr = r["pass_rate_bound"]
        print(f"| {r['case']} | {100 * r['ate_per_1pct_scale_m']:.2f} cm | {100 * r['allowed_scale_error']:.2f} % | "
              f"{r['depth_calls']} | {100 * r['depth_std_analytic']:.2f} / {100 * r['depth_std_monte_carlo']:.2f} % | "
              f"{100 * r['imu_gyro_tilt']['along']:.2f} / {100 * r['imu_visual_tilt']['along']:.2f} % | "
              f"{100 * r['imu_gyro_tilt']['vertical']:.2f} % | {100 * r['fused_along_gyro_tilt']:.2f} / "
              f"{100 * r['fused_along_visual_tilt']:.2f} % | {pr['depth_only']:.2f} / {pr['depth_and_imu_gyro_tilt']:.2f} / "
              f"{pr['depth_and_imu_visual_tilt']:.2f} |")
    print("\n| case | seed | depth run-mean scale error | depth-limited Sim(3) scale | its ATE alone | run: Sim(3) scale | run: ATE |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        for s, v in r["seeds"].items():
            run = v["run"]
            tail = f"{run['sim3_scale']:.3f} | {100 * run['ate_rmse_m']:.2f} cm" if run else "- | -"
            print(f"| {r['case']} | {s} | {100 * v['depth_run_mean_log_error']:+.2f} % | {v['depth_limited_sim3_scale']:.3f} | "
                  f"{100 * v['depth_limited_ate_m']:.2f} cm | {tail} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": " ".join(sys.argv), "vision_sigma_m": VISION_SIGMA_M,
                                         "vision_tilt_rad": VISION_TILT_RAD, "rows": rows}, indent=1))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
