"""``cgsim eval``: score from files, no re-simulation. Three kinds of input:

- ``cgsim eval RUN``: a mission run folder (run.json). Reads the per-agent trajectories and maps,
  the ground truth saved in the run folder and the server's merge output; rewrites metrics.json
  (``--no-write`` only prints) and, unless ``--no-report``, report.md and its figures.
- ``cgsim eval OUT``: a ``cgsim slam --out`` / ``cgsim agent --out`` folder (metrics.json beside
  trajectory.txt). Re-scores trajectory.txt against the dataset its metrics.json names
  (``--dataset`` overrides) and prints the new numbers beside the stored ones; writes nothing.
- ``cgsim eval --trajectory EST.txt --dataset DIR`` (or ``--groundtruth GT``): any TUM trajectory,
  e.g. another SLAM system's on a cgsim dataset (cgsim.eval.score, docs/metrics.md).
"""

from __future__ import annotations

import argparse

# the scoring options of the last two forms, with their defaults (None on the parser: "not given")
SCORING_DEFAULTS = {"align": "se3,sim3,origin", "max_dt": 0.02, "offset": 0.0, "rpe_delta": 1.0,
                    "rpe_unit": "frames", "frame": "camera"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = ("examples:\n"
                "  cgsim eval runs/demo                          # a mission run folder\n"
                "  cgsim eval runs/slam_office                   # a cgsim slam --out folder\n"
                "  cgsim eval --trajectory est.txt --dataset data/office/agent_0\n"
                "  cgsim eval --trajectory est_imu.txt --dataset data/office/agent_0/mav0 --frame imu\n"
                "association: each stamp of the shorter trajectory takes the nearest stamp of the other within\n"
                "--max-dt (evo's rule; no interpolation). Ground truth: groundtruth.txt holds camera poses\n"
                "T_world_cam; EuRoC's data.csv the IMU body's, converted with calib.yaml's T_cam_imu.")
    p.add_argument("run_dir", nargs="?", default=None,
                   help="a run folder written by cgsim run / demo, or a cgsim slam / agent --out folder")
    p.add_argument("--no-write", action="store_true", help="mission folders: print only; leave metrics.json and report.md alone "
                        "(a slam folder is never rewritten)")
    p.add_argument("--no-report", action="store_true", help="mission folders: do not rewrite report.md and the figures")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="the numbers as JSON: printed, or written to FILE")
    p.add_argument("--force", action="store_true",
                   help="mission folders: write the scores even when a file they need is missing or damaged "
                        "(default: refuse)")
    g = p.add_argument_group("scoring a trajectory file (--trajectory) or a cgsim slam folder")
    g.add_argument("--trajectory", metavar="EST", help="a TUM trajectory 'timestamp tx ty tz qx qy qz qw' (seconds)")
    g.add_argument("--dataset", metavar="DIR",
                   help="ground truth from DIR: a cgsim / TUM agent folder (groundtruth.txt), or an EuRoC mav0/ "
                        "folder or the folder holding it; for a slam folder, instead of the one metrics.json names")
    g.add_argument("--groundtruth", metavar="GT",
                   help="a ground-truth file instead: TUM text, or EuRoC state_groundtruth_estimate0/data.csv")
    g.add_argument("--calib", metavar="FILE", help="calib.yaml giving T_cam_imu for a frame conversion "
                   "(default: the dataset's)")
    g.add_argument("--frame", choices=["camera", "imu"], default=None,
                   help="what the estimate's poses are of: camera (T_world_cam, TUM's and cgsim's; default) or "
                        "imu (the IMU body, e.g. a VIO's output)")
    g.add_argument("--align", default=None, metavar="MODES",
                   help="comma list of se3, sim3, origin, none (default se3,sim3,origin)")
    g.add_argument("--max-dt", type=float, default=None, metavar="S",
                   help="largest stamp difference of a matched pair, seconds (default 0.02)")
    g.add_argument("--offset", type=float, default=None, metavar="S",
                   help="added to the estimate's stamps before matching, seconds (default 0)")
    g.add_argument("--rpe-delta", type=float, default=None, metavar="D", help="RPE step (default 1)")
    g.add_argument("--rpe-unit", choices=["frames", "m", "s"], default=None, help="unit of --rpe-delta (default frames)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cgsim.cli.main import CliError

    scoring = {k: getattr(args, k) for k in SCORING_DEFAULTS if getattr(args, k) is not None}
    if args.json not in (None, "-") and Path(args.json).is_dir() and args.run_dir is None:
        raise CliError(f"--json {args.json}: that is a folder; write `cgsim eval {args.json} --json` to print "
                       "the JSON, or --json FILE.json to write it")
    if args.trajectory is not None:
        if args.run_dir is not None:
            raise CliError(f"give either a folder ({args.run_dir}) or --trajectory, not both")
        if (args.dataset is None) == (args.groundtruth is None):
            raise CliError("--trajectory needs the ground truth: --dataset DIR or --groundtruth GT (one of them)")
        return _score_file(args, scoring)
    if args.run_dir is None:
        raise CliError("give a run folder, a cgsim slam --out folder, or --trajectory EST with --dataset DIR")
    d = Path(args.run_dir)
    if not d.exists():
        raise CliError(f"{d} does not exist")
    if not d.is_dir():
        raise CliError(f"{d} is not a folder (a trajectory file goes with --trajectory)")
    if args.groundtruth is not None:
        raise CliError("--groundtruth goes with --trajectory; a slam folder takes --dataset DIR")
    if (d / "run.json").is_file():
        given = sorted(f"--{k.replace('_', '-')}" for k in scoring) + (["--dataset"] if args.dataset else []) + \
            (["--calib"] if args.calib else [])
        if given:
            raise CliError(f"{d} is a mission run folder, scored from its own files; {', '.join(given)} "
                           "apply to a slam folder or --trajectory")
        return _mission(args, d)
    from cgsim.eval.score import is_slam_output

    if is_slam_output(d):
        return _score_slam(args, d, scoring)
    if (d / "rgb.txt").is_file() or (d / "groundtruth.txt").is_file():
        raise CliError(f"{d} is a dataset folder; score a trajectory against it with "
                       f"`cgsim eval --trajectory EST.txt --dataset {d}`")
    agents = sorted(p.name for p in d.glob("agent_*") if (p / "rgb.txt").is_file())
    if agents:
        raise CliError(f"{d} is a dataset (one folder per agent); score a trajectory against one with "
                       f"`cgsim eval --trajectory EST.txt --dataset {d / agents[0]}`")
    raise CliError(f"{d}: not a run folder (no run.json) nor a cgsim slam output (no metrics.json beside "
                   "trajectory.txt)")


def _mission(args, d) -> int:
    from cgsim import jsonio
    from cgsim.mission.report import metrics_table, pairs_table
    from cgsim.mission.rescore import rescore_run

    m = rescore_run(d, write=not args.no_write, report=not (args.no_write or args.no_report), force=args.force)
    if args.json is not None:
        _emit_json(m, args.json)
        return 0
    g = m.get("global_ate_rmse_m")
    print(f"{d}: mission {m.get('mission')} ({m.get('mode')}), global ATE "
          f"{'n/a' if g is None or g != g else f'{100 * g:.2f} cm'}")
    print(metrics_table(m))
    if m.get("pairs"):
        print()
        print(pairs_table(m))
    return 0


def _options(scoring: dict) -> dict:
    from cgsim.cli.main import CliError
    from cgsim.eval.trajectory import ALIGN_MODES

    o = dict(SCORING_DEFAULTS, **scoring)
    modes = tuple(a.strip() for a in str(o["align"]).split(",") if a.strip())
    bad = [a for a in modes if a not in ALIGN_MODES]
    if bad or not modes:
        raise CliError(f"--align: expected a comma list of {', '.join(ALIGN_MODES)}, got {o['align']!r}")
    if not o["max_dt"] >= 0:
        raise CliError(f"--max-dt: must be >= 0 seconds, got {o['max_dt']}")
    if not o["rpe_delta"] > 0:
        raise CliError(f"--rpe-delta: must be > 0, got {o['rpe_delta']}")
    frame = o.pop("frame")
    return {"frame": frame, "align": modes, "max_dt": o["max_dt"], "offset": o["offset"],
            "rpe_delta": o["rpe_delta"], "rpe_unit": o["rpe_unit"]}


def _score_file(args, scoring: dict) -> int:
    from cgsim.eval.score import score_trajectory_file

    m = score_trajectory_file(args.trajectory, dataset=args.dataset, groundtruth=args.groundtruth,
                              calib=args.calib, **_options(scoring))
    return _print_scores(args, m)


def _score_slam(args, d, scoring: dict) -> int:
    from cgsim.eval.score import score_slam_output

    m = score_slam_output(d, dataset=args.dataset, calib=args.calib, **_options(scoring))
    return _print_scores(args, m)


def _emit_json(m: dict, where: str) -> None:
    from pathlib import Path

    from cgsim import jsonio

    text = jsonio.dumps(m, indent=1)
    if where == "-":
        print(text)
    else:
        Path(where).write_text(text + "\n")
        print(f"wrote {where}")


def _print_scores(args, m: dict) -> int:
    if args.json == "-":
        _emit_json(m, "-")
        return 0
    print(format_scores(m))
    if args.json is not None:
        _emit_json(m, args.json)
    return 0


def format_scores(m: dict) -> str:
    """The text ``cgsim eval --trajectory`` / ``cgsim eval OUT`` prints: what was matched with what,
    then one row per alignment (cm), then the RPE."""
    import numpy as np

    from cgsim.mission.report import fmt

    def cm(v):  # two decimals: a 5 cm target needs the tenths, and 3 significant digits print 11 cm as "11"
        return "-" if v is None or not np.isfinite(v) else f"{100.0 * v:.2f}"

    a = m["association"]
    conv = f"; {m['groundtruth_converted']}" if m.get("groundtruth_converted") else ""
    what = "camera poses T_world_cam" if m["groundtruth_frame"] == "camera" else "IMU body poses T_world_imu"
    lines = [f"estimate:     {m['estimate']} ({m['estimate_poses']} poses)",
             f"ground truth: {m['groundtruth']} ({what}{conv}; {m['groundtruth_poses']} poses)",
             f"association:  {a['pairs']} pairs, nearest stamp within {a['max_dt_s']:g} s (evo's rule), "
             f"largest |dt| {1e3 * a['max_abs_dt_s']:.3g} ms" + (f", estimate offset {a['offset_s']:g} s"
                                                                  if a["offset_s"] else ""),
             ""]
    stored = m.get("stored")
    names = {"se3": "SE(3)", "sim3": "Sim(3)", "origin": "origin (first poses)", "none": "none"}
    flat = {"se3": "ate_rmse_m", "sim3": "ate_rmse_sim3_m", "origin": "ate_rmse_origin_m"}
    header = ["alignment", "ATE RMSE [cm]", "mean [cm]", "median [cm]", "max [cm]", "scale"]
    if stored is not None:
        header.append("metrics.json ATE [cm]")
    rows = []
    for mode, r in m["ate"].items():
        row = [names[mode], cm(r["rmse_m"]), cm(r["mean_m"]), cm(r["median_m"]), cm(r["max_m"]),
               f"{r['scale']:.4f}" if mode == "sim3" else "-"]
        if stored is not None:
            row.append(cm(stored.get(flat.get(mode, ""))))
        rows.append(row)
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    rp = m["rpe"]
    step = f"{rp['delta']:g} {'frame' if rp['delta_unit'] == 'frames' and rp['delta'] == 1 else rp['delta_unit']}"
    if "error" in rp:
        lines.append(f"RPE ({step}): not computed: {rp['error']}")
    else:
        lines.append(f"RPE ({step}, {rp['pairs']} pairs, unaligned estimate): translation RMSE "
                     f"{cm(rp['trans_rmse_m'])} cm, rotation RMSE {fmt(rp['rot_rmse_deg'])} deg")
    sb = m.get("scale_bound")
    if isinstance(sb, dict):
        b, k = sb.get("bound"), sb.get("sigmas")
        if isinstance(b, (int, float)) and b > 0:
            far = f", the run is {k:.1f} sigmas off" if isinstance(k, (int, float)) else ""
            lines.append(f"scale bound (metrics.json, docs/metrics.md): {100 * b:.2f} % ({sb.get('bound_applies')}){far}")
        else:
            lines.append(f"scale bound: {sb.get('bound_applies', 'not applicable')}")
    return "\n".join(lines)
