"""Re-merge finished run folders with the server's alignment variants and score them.

    .venv/bin/python benchmarks/align_remerge.py RUN_DIR [RUN_DIR ...] --out /tmp/rm --json results.json

Variants (server.align_config.AlignConfig): ``rigid`` (pose_graph=False: the paper's rigid
merge, the default), ``pose_graph`` (pose_graph=True: odometry + inter-agent edges),
``pose_graph+loops`` (pose_graph=True, loop_closure=True). Same agents' outputs for every variant (cgsim.eval.remerge), so the
differences are the server's alone. Prints one Markdown table; writes JSON with --json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# explicit flags: the defaults changed (pose graph off since session 4), and {} had silently
# become the rigid merge again
VARIANTS = {"rigid": {"pose_graph": False}, "pose_graph": {"pose_graph": True},
            "pose_graph+loops": {"pose_graph": True, "loop_closure": True}}


def main(argv=None) -> int:
    from dataclasses import replace

    from cgsim.eval.remerge import load_run_submaps, remerge_run
    from cgsim.mission.rescore import score_run
    from server.align_config import AlignConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default="/tmp/align_remerge")
    ap.add_argument("--json")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args(argv)
    rows = []
    for run in a.runs:
        subs = load_run_submaps(run)
        for v in a.variants.split(","):
            t0 = time.perf_counter()
            o = remerge_run(run, Path(a.out) / Path(run).name / v, replace(AlignConfig(), **VARIANTS[v]), submaps=subs)
            m = score_run(o)
            for p in m["pairs"]:
                rows.append({"run": str(run), "variant": v, "a": p["a"], "b": p["b"], "merged": p["merged"],
                             "trans_err_m": p["trans_err_m"], "rot_err_deg": p["rot_err_deg"],
                             "trans_err_fit_m": p["trans_err_fit_m"], "rot_err_fit_deg": p["rot_err_fit_deg"],
                             "trans_err_origin_m": p["trans_err_origin_m"], "rot_err_origin_deg": p["rot_err_origin_deg"],
                             "seconds": p["seconds"], "stages": {s["name"]: s["seconds"] for s in p["stages"]},
                             "global_ate_rmse_m": m["global_ate_rmse_m"],
                             "global_ate_per_agent_m": m.get("global_ate_per_agent_m"),
                             "mean_agent_ate_rmse_m": m["mean_agent_ate_rmse_m"],
                             "agent_ate_m": {n: x.get("ate_rmse_m") for n, x in m["agents"].items()},
                             "pose_graph": m.get("pose_graph"), "wall_s": time.perf_counter() - t0})
            r = rows[-1] if rows else None
            if r:
                print(f"{run} {v}: global ATE {100 * r['global_ate_rmse_m']:.1f} cm, mean agent "
                      f"{100 * r['mean_agent_ate_rmse_m']:.1f} cm", flush=True)
    cm = lambda x: "nan" if x is None else f"{100 * x:.1f}"  # noqa: E731
    print("| run | variant | pair | trans/rot err (local) | all-KF fit | first-frame | global ATE [cm] | mean agent ATE [cm] | ratio | seconds (stages) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        st = ", ".join(f"{k} {v:.1f}" for k, v in r["stages"].items())
        print(f"| {Path(r['run']).name} | {r['variant']} | {r['a']}-{r['b']} | {cm(r['trans_err_m'])} cm / "
              f"{r['rot_err_deg']:.2f} deg | {cm(r['trans_err_fit_m'])} cm / {r['rot_err_fit_deg']:.2f} deg | "
              f"{cm(r['trans_err_origin_m'])} cm / {r['rot_err_origin_deg']:.2f} deg | {cm(r['global_ate_rmse_m'])} | "
              f"{cm(r['mean_agent_ate_rmse_m'])} | {r['global_ate_rmse_m'] / r['mean_agent_ate_rmse_m']:.2f} | "
              f"{r['seconds']:.1f} ({st}) |")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
