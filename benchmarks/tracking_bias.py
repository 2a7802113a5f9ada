"""Where a single-agent run loses its along-track length, and whether tracking is biased
against a map built at the true poses (docs/slam.md "Session 7").

    MUJOCO_GL=egl NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/tracking_bias.py \
        --cases hall_fast --depth oracle --mode true-map [--config V.yaml] [--json out.json]

Modes (both on the datasets of benchmarks/slam.py, rendered into ``--cache`` if missing):

  budget    The agent runs as usual. Each frame's along-track motion (projected on the direction
            of its true step) is split into the tracking step (previous returned pose -> tracked
            pose), local BA at keyframe insertion (tracked -> returned pose) and later changes
            (returned -> final trajectory). The sums against the true length say which stage
            makes a short or long scale.
  true-map  After each frame the agent carries on with the ground-truth pose: the tracker's
            result is recorded, then replaced, so keyframes, map and the next prior all use the
            truth. The tracked pose's along-track error against the truth is then tracking's own
            bias for that mapping schedule, split by frames since the last keyframe.

Poses are relative to the first camera, as the agent's map frame is. Frames whose true step is
shorter than ``--min-step`` are left out of the ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def run_case(ds: Path, mode: str, cfg_dict: dict, depth: str, min_step: float) -> dict:
    from agents.agent import SlamAgent
    from agents.config import SlamConfig
    from cgsim.datasets import load_sequence
    from cgsim.models.depth import depth_model_from_config

    cfg = SlamConfig.from_dict(cfg_dict).replace(depth={"model": depth})
    seq = load_sequence(ds)
    model = depth_model_from_config(cfg.depth)
    agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, model, motion_prior=cfg.motion_prior.kind)
    T_gt = np.asarray(seq.gt_poses)
    T_gt = np.linalg.inv(T_gt[0]) @ T_gt  # relative to the first camera: the agent's map frame
    cur = {"i": 0, "since": 0}
    tracked: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    track = agent.tracker.track

    def track_and_record(gmap, rgb, T_init, *a, **k):
        res = track(gmap, rgb, T_init, *a, **k)
        tracked[cur["i"]] = (res.T_world_cam.copy(), np.asarray(T_init, dtype=np.float64).copy(), cur["since"])
        if mode == "true-map":
            res = dataclasses.replace(res, T_world_cam=T_gt[cur["i"]].copy())
        return res

    agent.tracker.track = track_and_record  # this agent's tracker only
    returned = []
    for i in range(len(seq)):
        cur["i"] = i
        cur["since"] = i - agent.keyframes[-1].index if agent.keyframes else 0
        frame = seq.frame(i)
        gt = seq.ground_truth(i) if model.uses_ground_truth else None
        returned.append(agent.process(frame, gt))
    agent.finish()
    _, T_final = agent.trajectory
    n = len(returned)
    steps = T_gt[1:n, :3, 3] - T_gt[:n - 1, :3, 3]
    length = np.linalg.norm(steps, axis=1)
    ok = length > min_step
    d = steps / np.maximum(length, 1e-12)[:, None]   # direction of each true step
    rows = {"case": ds.parent.name, "mode": mode, "depth": depth, "frames": n, "min_step_m": min_step,
            "keyframes": len(agent.keyframes)}
    if mode == "budget":
        trk = ins = later = 0.0
        for j in range(1, n):
            if j not in tracked:
                continue
            dj = d[j - 1]
            trk += float((tracked[j][0][:3, 3] - returned[j - 1][:3, 3]) @ dj)
            ins += float((returned[j][:3, 3] - tracked[j][0][:3, 3]) @ dj)
            later += float(((T_final[j][:3, 3] - returned[j][:3, 3]) - (T_final[j - 1][:3, 3] - returned[j - 1][:3, 3])) @ dj)
        true_len = float(np.sum(length))
        ratios = [float((tracked[j][0][:3, 3] - returned[j - 1][:3, 3]) @ d[j - 1] / length[j - 1])
                  for j in range(1, n) if j in tracked and ok[j - 1]]
        rows.update(true_length_m=true_len, tracking_m=trk, insertion_ba_m=ins, later_m=later,
                    estimate_m=trk + ins + later, tracking_ratio=trk / true_len,
                    estimate_ratio=(trk + ins + later) / true_len,
                    step_ratio_median=float(np.median(ratios)) if ratios else float("nan"),
                    step_ratio_p5_p95=[float(np.percentile(ratios, 5)), float(np.percentile(ratios, 95))] if ratios else None)
    else:
        err, prior_err, since, step = [], [], [], []
        for j in range(1, n):
            if j not in tracked or not ok[j - 1]:
                continue
            dj = d[j - 1]
            err.append(float((tracked[j][0][:3, 3] - T_gt[j, :3, 3]) @ dj))
            prior_err.append(float((tracked[j][1][:3, 3] - T_gt[j, :3, 3]) @ dj))
            since.append(tracked[j][2])
            step.append(float(length[j - 1]))
        err, prior_err, since = np.array(err), np.array(prior_err), np.array(since)
        mean_step = float(np.mean(step)) if step else float("nan")
        rows.update(tracked_frames=len(err), mean_error_m=float(err.mean()), rms_error_m=float(np.sqrt((err ** 2).mean())),
                    prior_mean_error_m=float(prior_err.mean()), prior_rms_error_m=float(np.sqrt((prior_err ** 2).mean())),
                    mean_step_m=mean_step, bias_fraction_of_step=float(err.mean()) / mean_step,
                    by_frames_since_keyframe={int(k): {"n": int((since == k).sum()), "mean_error_m": float(err[since == k].mean())}
                                              for k in sorted(set(since.tolist()))})
    return rows


def main(argv=None) -> int:
    from slam import build_dataset, load_overrides

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default="/tmp/cgsim_slam_bench", help="dataset cache folder (benchmarks/slam.py's)")
    ap.add_argument("--cases", default="hall_fast")
    ap.add_argument("--mode", choices=("budget", "true-map"), default="budget")
    ap.add_argument("--depth", default="simulated", help="depth model name (simulated, oracle, ...)")
    ap.add_argument("--depth-seed", type=int, default=None)
    ap.add_argument("--config", default=None, help="SlamConfig YAML")
    ap.add_argument("--min-step", type=float, default=0.02, help="true steps shorter than this [m] are left out")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cfg = load_overrides(args.config, args.depth_seed)
    out = []
    for case in args.cases.split(","):
        r = run_case(build_dataset(case, Path(args.cache)), args.mode, cfg, args.depth, args.min_step)
        r["config"] = cfg
        out.append(r)
        if args.mode == "budget":
            print(f"{case}: true {r['true_length_m']:.3f} m, tracking steps {r['tracking_m']:.3f} m "
                  f"({r['tracking_ratio']:.4f}), BA at insertion {100 * r['insertion_ba_m']:+.1f} cm, "
                  f"later {100 * r['later_m']:+.1f} cm, estimate {r['estimate_ratio']:.4f}; step ratio median "
                  f"{r['step_ratio_median']:.3f}", flush=True)
        else:
            by = ", ".join(f"{k}: {100 * v['mean_error_m']:+.2f} cm (n {v['n']})" for k, v in r["by_frames_since_keyframe"].items())
            print(f"{case}: tracked pose vs truth along the track: mean {100 * r['mean_error_m']:+.2f} cm, rms "
                  f"{100 * r['rms_error_m']:.2f} cm ({100 * r['bias_fraction_of_step']:+.1f} % of a "
                  f"{100 * r['mean_step_m']:.1f} cm step); prior {100 * r['prior_mean_error_m']:+.2f} / "
                  f"{100 * r['prior_rms_error_m']:.2f} cm; by frames since the last keyframe: {by}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
