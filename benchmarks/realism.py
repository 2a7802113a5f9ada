"""Benchmark sensor realism (cgsim.sim.realism): its cost per knob, the warp approximation's
error against exact renders, and single-agent SLAM accuracy per preset.

    MUJOCO_GL=egl .venv/bin/python benchmarks/realism.py speed --json benchmarks/results/realism_speed.json
    MUJOCO_GL=egl NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/realism.py ate \\
        --cases office_desk,hall_slow,hall_square --presets clean,phone --json benchmarks/results/realism_ate.json

``speed``: ms per frame of ``World.frame`` (160x120, office, desk-sweep unless told) for no
realism and for every variant of ``REALISM_VARIANTS`` (clean / phone / harsh / each knob at
harsh strength), with the mean number of exposure time samples per frame; then, for the
blur + rolling-shutter knobs of phone and harsh, the PSNR of the default ``warp`` images
against the exact ``render`` method (one render per time sample) and against the
``render`` method at the knobs' full sample count without adaptive sampling.

``ate``: builds each case of benchmarks/slam.py (same scene, profile, seconds, 160x120,
10 Hz, seed) with ``cgsim dataset --preset P`` into ``--cache`` and runs
``agents.runner.run_slam`` on it (IMU prior, simulated depth by default), printing ATE per
preset and the ratio to ``clean``. Presets: any ``cgsim dataset --preset`` name (clean, phone,
harsh, ``camera.<knob>`` = one knob at harsh strength) or ``phone.camera.<knob>`` /
``phone.imu.<knob>`` (one knob at its phone strength). ``--cfg`` overrides the SLAM config (JSON)
and ``--tag`` labels the runs, for before/after comparisons on the same datasets.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _machine() -> dict:
    import numpy as np

    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    return {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
            "cpus": os.cpu_count(), "loadavg": load, "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# ----------------------------------------------------------------------------- speed
def _time_frames(cfg, frames: int, repeats: int) -> tuple[list[float], list[float], float]:
    """Wall and process-CPU ms per frame (one value per repeat), mean time samples per frame."""
    from cgsim.sim.world import World

    per, cpu = [], []
    samples = []
    with World(cfg) as w:
        ks = list(range(1, min(w.n_frames, frames + 1)))
        w.frame(0, 0)
        for _ in range(repeats):
            if w.realism is not None:  # fresh state (AE loop, caches) for every repeat
                from cgsim.sim.realism import RealismRuntime

                w.realism = RealismRuntime(cfg, w.intrinsics, len(cfg.agents))
                w.frame(0, 0)
            t0, c0 = time.perf_counter(), time.process_time()
            for k in ks:
                _, gt = w.frame(0, k)
                samples.append(gt.extra.get("samples", 1 if w.realism is None else 0))
            per.append(1000.0 * (time.perf_counter() - t0) / len(ks))
            cpu.append(1000.0 * (time.process_time() - c0) / len(ks))
    import numpy as np

    return per, cpu, float(np.mean(samples)) if samples else 0.0


def speed(args) -> dict:
    import numpy as np

    from cgsim.sim.realism import REALISM_VARIANTS
    from cgsim.sim.world import WorldConfig

    base = WorldConfig.simple(args.scene, n_agents=1, profile=args.profile, duration_s=args.frames / 10 + 1,
                              width=args.width, height=args.height, seed=args.seed)
    rows = []
    names = ["none"] + [n for n in REALISM_VARIANTS if args.variants is None or n in args.variants.split(",")]
    for name in names:
        cfg = base if name == "none" else REALISM_VARIANTS[name](base)
        per, cpu, samples = _time_frames(cfg, args.frames, args.repeats)
        rows.append({"variant": name, "ms_per_frame_median": float(np.median(per)),
                     "ms_per_frame_min": float(np.min(per)), "ms_per_frame_max": float(np.max(per)),
                     "cpu_ms_per_frame_median": float(np.median(cpu)), "mean_time_samples": samples})
        print(f"{name:28s} {np.median(per):7.1f} ms/frame (min {np.min(per):.1f}, max {np.max(per):.1f})  "
              f"CPU {np.median(cpu):7.1f} ms/frame  time samples/frame {samples:.1f}", flush=True)
    acc = warp_accuracy(base, args.frames)
    return {"rows": rows, "warp_accuracy": acc}


def _psnr(a, b) -> float:
    import numpy as np

    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def warp_accuracy(base, frames: int) -> list[dict]:
    """PSNR of blur + rolling shutter made by warping vs by rendering each sample."""
    from dataclasses import replace

    import numpy as np

    from cgsim.sim.realism import PRESETS, CameraEffects
    from cgsim.sim.world import World

    out = []
    for preset in ("phone", "harsh"):
        cam = PRESETS[preset].camera
        mb, rs = cam.motion_blur, cam.rolling_shutter
        variants = {
            "warp": CameraEffects(motion_blur=replace(mb, method="warp"), rolling_shutter=replace(rs, method="warp")),
            "render": CameraEffects(motion_blur=replace(mb, method="render"), rolling_shutter=replace(rs, method="render")),
            "render_full": CameraEffects(motion_blur=replace(mb, method="render", max_step_px=0.0),
                                         rolling_shutter=replace(rs, method="render", max_step_px=0.0)),
        }
        imgs = {}
        clean = []
        for name, fx in variants.items():
            with World(base.with_(camera_effects=fx)) as w:
                imgs[name] = [w.frame(0, k)[0].rgb for k in range(1, min(w.n_frames, frames + 1))]
                if not clean:
                    w.realism, keep = None, w.realism
                    clean = [w.frame(0, k)[0].rgb for k in range(1, min(w.n_frames, frames + 1))]
                    w.realism = keep
        row = {"preset": preset}
        for a, b in (("warp", "render"), ("render", "render_full"), ("warp", "render_full")):
            p = [_psnr(x, y) for x, y in zip(imgs[a], imgs[b])]
            row[f"psnr_{a}_vs_{b}_db_median"] = float(np.median(p))
            row[f"psnr_{a}_vs_{b}_db_min"] = float(np.min(p))
        p = [_psnr(x, y) for x, y in zip(imgs["render_full"], clean)]
        row["psnr_render_full_vs_no_blur_db_median"] = float(np.median(p))
        out.append(row)
        print(f"{preset}: PSNR warp vs render {row['psnr_warp_vs_render_db_median']:.1f} dB "
              f"(min {row['psnr_warp_vs_render_db_min']:.1f}); adaptive render vs full count "
              f"{row['psnr_render_vs_render_full_db_median']:.1f} dB; warp vs full "
              f"{row['psnr_warp_vs_render_full_db_median']:.1f} dB; full vs no blur "
              f"{row['psnr_render_full_vs_no_blur_db_median']:.1f} dB", flush=True)
    return out


# ----------------------------------------------------------------------------- ATE
_PHONE_KNOB = r"""
import sys
import cgsim.sim.realism as R
name = {name!r}
kind, _, knob = name[len("phone."):].partition(".")
ph = R.PRESETS["phone"]
if kind == "camera":
    R.PRESETS[name] = R.Preset(name, "phone camera knob alone", R.CameraEffects(**{{knob: getattr(ph.camera, knob)}}),
                               R.ImuEffects())
else:
    R.PRESETS[name] = R.Preset(name, "phone IMU knob alone", R.CameraEffects(),
                               R.ImuEffects(**{{knob: getattr(ph.imu, knob)}}))
from cgsim.cli.main import main
sys.exit(main({argv!r}))
"""
"""``--presets phone.camera.vignetting`` etc.: one knob of ``phone`` alone, at its phone strength
(``camera.<knob>`` names are the knob alone at its *harsh* strength)."""


def build_dataset(case: str, preset: str, seed: int, cache: Path) -> Path:
    from slam import CASES

    spec = CASES[case]
    root = cache / f"{case}_{preset}_s{seed}"
    agent = root / "agent_0"
    if (agent / "rgb.txt").exists():
        return agent
    cli = ["dataset", "--scene", spec["scene"], "--agents", "1",
           "--profile", spec["profile"], "--seconds", str(spec["seconds"]), "--seed", str(seed),
           "--out", str(root), "--quiet"]
    if preset != "none":
        cli += ["--preset", preset]
    if preset.startswith("phone."):
        # one knob alone at its *phone* strength: registered as a preset in the child process only
        cmd = [sys.executable, "-c", _PHONE_KNOB.format(name=preset, argv=cli)]
    else:
        cmd = [sys.executable, "-m", "cgsim.cli.main", *cli]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    print("building", case, preset, ":", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, env=env)
    return agent


def ate(args) -> dict:
    from slam import run_case

    cache = Path(args.cache)
    rows = []
    for case in args.cases.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            for preset in args.presets.split(","):
                ds = build_dataset(case, preset, seed, cache)
                t0 = time.time()
                cfg = json.loads(args.cfg) if args.cfg else {}
                tag = f"_{args.tag}" if args.tag else ""
                m = run_case(ds, cache / "runs" / f"{case}_{preset}_s{seed}{tag}", args.prior, args.depth, cfg,
                             False, None)
                rows.append({"case": case, "seed": seed, "preset": preset, "tag": args.tag, "cfg": cfg,
                             "wall_s": time.time() - t0,
                             "ate_rmse_m": m["ate_rmse_m"], "ate_rmse_sim3_m": m.get("ate_rmse_sim3_m"),
                             "sim3_scale": m.get("sim3_scale"), "psnr_db": m.get("psnr_db"),
                             "keyframes": m.get("keyframes"), "frames": m.get("frames")})
                print(f"{case:12s} seed {seed} {preset:6s} ATE {100 * m['ate_rmse_m']:7.2f} cm  "
                      f"sim3 {100 * (m.get('ate_rmse_sim3_m') or float('nan')):7.2f} cm  "
                      f"PSNR {m.get('psnr_db', float('nan')):5.1f}", flush=True)
    print()
    print(ate_table(rows))
    print()
    print(ate_summary(rows))
    return {"rows": rows, "prior": args.prior, "depth": args.depth}


def ate_summary(rows: list[dict]) -> str:
    """Per case and preset (other than clean): mean ATE over the seeds, the ratio of the means to
    clean's, and the worst single-seed ratio (the issue-#8 criterion: phone within 1.5x clean)."""
    import numpy as np

    lines = ["| case | preset | seeds | mean clean ATE cm | mean ATE cm | ratio of means | worst seed ratio |",
             "|---|---|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in rows):
        clean = {r["seed"]: r["ate_rmse_m"] for r in rows if r["case"] == case and r["preset"] == "clean"}
        for preset in dict.fromkeys(r["preset"] for r in rows if r["case"] == case and r["preset"] != "clean"):
            by = {r["seed"]: r["ate_rmse_m"] for r in rows if r["case"] == case and r["preset"] == preset}
            seeds = [k for k in by if k in clean]
            if not seeds:
                continue
            mc, mp = float(np.mean([clean[k] for k in seeds])), float(np.mean([by[k] for k in seeds]))
            worst = max(by[k] / clean[k] for k in seeds)
            lines.append(f"| {case} | {preset} | {len(seeds)} | {100 * mc:.2f} | {100 * mp:.2f} | "
                         f"{mp / mc:.2f}x | {worst:.2f}x |")
    return "\n".join(lines)


def ate_table(rows: list[dict]) -> str:
    import numpy as np

    presets = list(dict.fromkeys(r["preset"] for r in rows))
    lines = ["| case | seed | " + " | ".join(f"{p} ATE cm" for p in presets) + " | "
             + " | ".join(f"{p}/clean" for p in presets if p != "clean") + " |"]
    lines.append("|" + "---|" * (2 + len(presets) + len([p for p in presets if p != "clean"])))
    for case, seed in dict.fromkeys((r["case"], r["seed"]) for r in rows):
        by = {r["preset"]: r["ate_rmse_m"] for r in rows if r["case"] == case and r["seed"] == seed}
        cells = [f"{100 * by[p]:.2f}" if p in by else "-" for p in presets]
        ratios = [f"{by[p] / by['clean']:.2f}x" if p in by and "clean" in by else "-"
                  for p in presets if p != "clean"]
        lines.append(f"| {case} | {seed} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")
    _ = np
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("speed", help="ms/frame per realism variant and the warp's accuracy")
    s.add_argument("--scene", default="office")
    s.add_argument("--profile", default="desk-sweep")
    s.add_argument("--frames", type=int, default=40)
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--width", type=int, default=160)
    s.add_argument("--height", type=int, default=120)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--variants", default=None, help="comma list of REALISM_VARIANTS names (default all)")
    s.add_argument("--json", default=None)
    a = sub.add_parser("ate", help="single-agent SLAM ATE per realism preset")
    a.add_argument("--cases", default="office_desk,hall_slow,hall_square", help="cases of benchmarks/slam.py")
    a.add_argument("--presets", default="clean,phone", help="'none' builds without --preset")
    a.add_argument("--seeds", default="0")
    a.add_argument("--prior", default="imu")
    a.add_argument("--depth", default="simulated")
    a.add_argument("--cache", default="/tmp/cgsim_realism_bench")
    a.add_argument("--cfg", default=None, help="SlamConfig overrides as JSON, e.g. "
                   "'{\"tracking\": {\"vignetting_compensation\": false}}'")
    a.add_argument("--tag", default="", help="label of this configuration (run folder suffix, JSON rows)")
    a.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    info = {"argv": sys.argv[1:], "machine_before": _machine()}
    res = speed(args) if args.what == "speed" else ate(args)
    info.update(res)
    info["machine_after"] = _machine()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(info, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
