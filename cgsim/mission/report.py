"""report.md + PNG figures of a run folder, and the tables ``cgsim compare`` / ``ablate`` print.

    write_report("runs/tiny", metrics)   # runs/tiny/report.md, runs/tiny/fig_*.png

Figures (beside report.md): ``fig_trajectories_before.png`` (each agent's estimate in its own
frame, SE(3)-aligned to its own ground truth: what one agent gets alone),
``fig_trajectories_after.png`` (the merged agents in the reference frame with the single
global SE(3) alignment, i.e. the global map's consistency), ``fig_bandwidth.png`` (per link,
up and down, KB/s of simulation time) and ``fig_keyframes.png`` (rendered vs real keyframes).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["write_report", "FIGURES", "metrics_table", "compare_table", "SLAM_ROWS", "parse_report_numbers",
           "fmt"]

FIGURES = ("fig_trajectories_before.png", "fig_trajectories_after.png", "fig_bandwidth.png", "fig_keyframes.png")


def fmt(v, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return f"{int(v)}{unit}"
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "n/a"
        a = abs(v)
        s = f"{v:.3g}" if a < 1000 else f"{v:,.0f}"
        return s + unit
    return str(v)


def _cm(v):
    return None if v is None or not isinstance(v, (int, float)) or not math.isfinite(v) else 100.0 * v


def _imu_scale_cell(r) -> str | None:
    """``imu_scale`` (cgsim.eval.imu_scale, no ground truth) as "scale ± std"; "error" when the
    check failed on this agent's files, None ("-") when it could not run (no gyro, no imu0)."""
    if not isinstance(r, dict):
        return None
    if "error" in r:
        return "error"
    s, sd = r.get("scale"), r.get("std")
    if not isinstance(s, (int, float)) or not math.isfinite(s):
        return "n/a"
    return f"{s:.3f} ± {sd:.3f}" if isinstance(sd, (int, float)) and math.isfinite(sd) else f"{s:.3f}"


def _scale_bound_cell(r) -> str | None:
    """``scale_bound`` (cgsim.eval.scale_observability) as "bound, how many sigmas the run is
    off": e.g. "0.57 %, 2.8σ". "error" when it failed, None ("-") when it could not be had."""
    if not isinstance(r, dict):
        return None
    if "error" in r:
        return "error"
    b, k = r.get("bound"), r.get("sigmas")
    if not isinstance(b, (int, float)) or not math.isfinite(b) or b <= 0:
        return "n/a"
    return f"{100 * b:.2f} %, {k:.1f}σ" if isinstance(k, (int, float)) and math.isfinite(k) else f"{100 * b:.2f} %"


AGENT_COLUMNS = (
    ("ATE [cm]", lambda m: _cm(m.get("ate_rmse_m"))),
    ("ATE Sim3 [cm]", lambda m: _cm(m.get("ate_rmse_sim3_m"))),
    ("RPE [cm]", lambda m: _cm((m.get("rpe") or {}).get("trans_rmse_m"))),
    ("PSNR [dB]", lambda m: m.get("psnr_db")),
    ("SSIM", lambda m: m.get("ssim")),
    ("depth L1 [cm]", lambda m: _cm(m.get("depth_l1"))),
    ("frames", lambda m: m.get("frames")),
    ("KFs", lambda m: m.get("keyframes")),
    ("Gaussians", lambda m: m.get("gaussians")),
    ("fps", lambda m: m.get("fps")),
    ("up [KB]", lambda m: None if m.get("bytes_up") is None else m["bytes_up"] / 1000.0),
    ("down [KB]", lambda m: None if m.get("bytes_down") is None else m["bytes_down"] / 1000.0),
    ("up [KB/s]", lambda m: None if m.get("bytes_up_per_s") is None else m["bytes_up_per_s"] / 1000.0),
    # the scale the trajectory needs onto ground truth, and what the IMU alone makes of it
    ("Sim3 scale", lambda m: f"{m['sim3_scale']:.3f}" if isinstance(m.get("sim3_scale"), float)
     and math.isfinite(m["sim3_scale"]) else None),
    ("IMU scale", lambda m: _imu_scale_cell(m.get("imu_scale"))),
    # the best any estimator could know the scale to, and how far this run is from it
    ("scale bound", lambda m: _scale_bound_cell(m.get("scale_bound"))),
)


SLAM_ROWS = (
    # a ``cgsim slam`` / ``cgsim agent --out`` metrics.json (flat, one agent), for ``cgsim compare``
    ("ATE [cm]", lambda m: _cm(m.get("ate_rmse_m"))),
    ("ATE Sim3 [cm]", lambda m: _cm(m.get("ate_rmse_sim3_m"))),
    ("ATE origin [cm]", lambda m: _cm(m.get("ate_rmse_origin_m"))),
    ("Sim3 scale", lambda m: m.get("sim3_scale")),
    ("IMU scale", lambda m: _imu_scale_cell(m.get("imu_scale"))),
    ("scale bound", lambda m: _scale_bound_cell(m.get("scale_bound"))),
    *((label, lambda m, k=k: m.get(k)) for label, k in (
        ("PSNR [dB]", "psnr_db"), ("SSIM", "ssim"), ("frames", "frames"), ("keyframes", "keyframes"),
        ("Gaussians", "gaussians"), ("fps", "fps"), ("peak RSS [MiB]", "peak_rss_mib"),
        ("depth model", "depth_model"), ("motion prior", "motion_prior"), ("dataset", "dataset"))),
)


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def metrics_table(metrics: dict) -> str:
    """Markdown table: one row per agent (AGENT_COLUMNS)."""
    rows = [[n] + [fmt(f(m)) for _, f in AGENT_COLUMNS] for n, m in metrics.get("agents", {}).items()]
    return _md_table(["agent"] + [c for c, _ in AGENT_COLUMNS], rows)


def pairs_table(metrics: dict) -> str:
    """Per pair: the error at the matched keyframes (``trans_err_m``, docs/metrics.md) and the
    error against the all-keyframe fit (``trans_err_fit_m``, includes the agents' drift), and how
    far the estimate moves under opposite 5 % depth errors (``depth_sensitivity_m``, no ground truth
    needed: > 50 cm is not merged, docs/alignment.md)."""
    rows = [[str(p["a"]), str(p["b"]), fmt(p.get("merged")), fmt(_cm(p.get("trans_err_m"))), fmt(p.get("rot_err_deg")),
             fmt(_cm(p.get("trans_err_fit_m"))), fmt(p.get("rot_err_fit_deg")),
             fmt(_cm(p.get("depth_sensitivity_m"))), fmt(p.get("seconds")), str(p.get("reason") or "")]
            for p in metrics.get("pairs", [])]
    return _md_table(["a", "b", "merged", "trans err [cm]", "rot err [deg]", "trans err, all-KF fit [cm]",
                      "rot err, all-KF fit [deg]", "depth sensitivity [cm]", "seconds", "reason"], rows)


SUMMARY_KEYS = (
    ("global ATE [cm]", lambda m: _cm(m.get("global_ate_rmse_m"))),
    ("mean agent ATE [cm]", lambda m: _cm(m.get("mean_agent_ate_rmse_m"))),
    ("merged agents", lambda m: len(m.get("merged") or [])),
    ("pairs merged", lambda m: sum(1 for p in m.get("pairs", []) if p.get("merged"))),
    ("mean pair trans err [cm]", lambda m: _cm(_mean([p.get("trans_err_m") for p in m.get("pairs", []) if p.get("merged")]))),
    ("mean pair rot err [deg]", lambda m: _mean([p.get("rot_err_deg") for p in m.get("pairs", []) if p.get("merged")])),
    ("mean PSNR [dB]", lambda m: _mean([a.get("psnr_db") for a in m.get("agents", {}).values()])),
    ("keyframes (all agents)", lambda m: sum(int(a.get("keyframes") or 0) for a in m.get("agents", {}).values())),
    ("bytes up (all) [KB]", lambda m: None if m.get("bytes_up_total") is None else m["bytes_up_total"] / 1000.0),
    ("bytes down (all) [KB]", lambda m: None if m.get("bytes_down_total") is None else m["bytes_down_total"] / 1000.0),
    ("wall seconds", lambda m: m.get("wall_seconds")),
    ("peak RSS [MiB]", lambda m: m.get("peak_rss_mib")),
)


def _mean(xs):
    xs = [float(x) for x in xs if isinstance(x, (int, float)) and math.isfinite(float(x))]
    return float(np.mean(xs)) if xs else None


def compare_table(runs: dict[str, dict], keys=None) -> str:
    """Markdown: the summary numbers of several runs side by side, with deltas against the first.
    ``keys``: (label, metrics -> value) rows; default the mission rows (SUMMARY_KEYS, then the
    first AGENT_COLUMNS of every agent)."""
    names = list(runs)
    header = ["metric"] + names + ([f"delta ({n} - {names[0]})" for n in names[1:]] if len(names) > 1 else [])
    rows = []
    if keys is None:
        keys = list(SUMMARY_KEYS)
        agent_names = []
        for m in runs.values():
            for a in m.get("agents", {}):
                if a not in agent_names:
                    agent_names.append(a)
        for a in agent_names:
            for label, f in AGENT_COLUMNS[:6]:
                keys.append((f"{a} {label}", lambda m, a=a, f=f: f(m.get("agents", {}).get(a, {}))))
    for label, f in keys:
        vals = [f(m) for m in runs.values()]
        row = [label] + [fmt(v) for v in vals]
        for v in vals[1:]:
            ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))
                     for x in (v, vals[0]))
            row.append(("+" if ok and v - vals[0] >= 0 else "") + fmt(v - vals[0]) if ok else "-")
        rows.append(row)
    return _md_table(header, rows)


# ------------------------------------------------------------------------------ figures
def _read_bandwidth(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    lines = path.read_text().strip().splitlines()
    head = lines[0].split(",")
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]]) if len(lines) > 1 else \
        np.zeros((0, len(head)))
    return data[:, 0] if len(data) else np.zeros(0), {h: data[:, i] for i, h in enumerate(head) if i > 0}


def _figures(run_dir: Path, metrics: dict) -> dict[str, str]:
    from cgsim.datasets import read_tum_trajectory
    from cgsim.eval import align_trajectory, apply_alignment, image_grid, plot_bandwidth, plot_trajectories_topview

    made: dict[str, str] = {}
    names = list(metrics.get("agents", {}))
    est, gts = {}, {}
    for n in names:
        tp, gp = run_dir / "agents" / n / "trajectory.txt", run_dir / "gt" / f"{n}.txt"
        if not (tp.is_file() and gp.is_file()):
            continue
        t, T = read_tum_trajectory(tp)
        tg, Tg = read_tum_trajectory(gp)
        m = min(len(T), len(Tg))
        if m >= 3:
            est[f"{n} (own frame, SE3-aligned)"] = align_trajectory(T[:m], Tg[:m], "se3")[0]
        gts[f"{n} ground truth"] = Tg
    if est:
        plot_trajectories_topview(run_dir / FIGURES[0], est, gts,
                                  title="before alignment: each agent alone (own SE(3) fit)")
        made["before"] = FIGURES[0]
    summary = run_dir / "summary.json"
    T_align = metrics.get("global_T_align")
    if summary.is_file() and T_align is not None:
        s = json.loads(summary.read_text())
        after = {}
        for n, rel in s.get("agent_files", {}).items():
            f = run_dir / rel
            if f.is_file() and f.stat().st_size:
                _, T = read_tum_trajectory(f)
                after[f"{n} (global map)"] = apply_alignment(T, np.asarray(T_align))
        if after:
            plot_trajectories_topview(run_dir / FIGURES[1], after, gts,
                                      title="after alignment: merged keyframes, one SE(3) fit for all")
            made["after"] = FIGURES[1]
    bwp = run_dir / "bandwidth.csv"
    if bwp.is_file():
        t, cols = _read_bandwidth(bwp)
        if len(t) >= 2:
            series = {}
            for h, v in cols.items():
                if not h.endswith("_bytes"):
                    continue  # *_sent: offered load, not what the link carried
                dt = np.diff(t)
                rate = np.diff(v) / np.where(dt > 0, dt, np.nan)
                series[h.replace("_bytes", "")] = (t[1:], np.nan_to_num(rate))
            plot_bandwidth(run_dir / FIGURES[2], series, title="link usage (simulation time)")
            made["bandwidth"] = FIGURES[2]
    rendered, real, titles = _keyframe_pairs(run_dir, names)
    if rendered:
        image_grid(run_dir / FIGURES[3], rendered, real, titles)
        made["keyframes"] = FIGURES[3]
    return made


def _keyframe_pairs(run_dir: Path, names: list[str], per_agent: int = 3):
    import torch

    from cgsim.datasets import read_tum_trajectory
    from cgsim.splat.gaussian_map import GaussianMap
    from cgsim.splat.rasterize import render

    facts = json.loads((run_dir / "run.json").read_text())
    rendered, real, titles = [], [], []
    for n in names:
        d = run_dir / "agents" / n
        if not (d / "map.ply").is_file() or not (d / "keyframes.npz").is_file():
            continue
        kz = np.load(d / "keyframes.npz")
        if len(kz["index"]) == 0 or (d / "keyframes.txt").stat().st_size == 0:
            continue
        _, Tk = read_tum_trajectory(d / "keyframes.txt")
        g = GaussianMap.from_ply(d / "map.ply")
        cam = facts["agents"][n]["camera"]
        pick = np.unique(np.linspace(0, len(Tk) - 1, min(per_agent, len(Tk))).round().astype(int))
        for j in pick:
            with torch.no_grad():
                out = render(g, Tk[j], np.asarray(cam["K"]), int(cam["width"]), int(cam["height"]))
            rendered.append(out.color.clamp(0, 1).numpy())
            real.append(kz["rgb"][j])
            titles.append(f"{n} kf {int(kz['index'][j])}")
    return rendered, real, titles


# ------------------------------------------------------------------------------ report
def _overlap_lines(o: dict) -> list[str]:
    """The overlap graph's scores (metrics["overlaps"]) beside the encodings' on the same pairs."""
    if "error" in o:
        return [f"Cross-agent overlaps: not scored ({o['error']}).", ""]
    if "at_threshold" not in o:
        return []
    at = o["at_threshold"]
    lines = [f"Cross-agent overlaps (`overlaps.csv`, predicted from the merged map; {o['predicted_pairs']} rows at "
             f">= 0.05): {at['true_positives']} of the {o['covisible']} truly covisible keyframe pairs (of "
             f"{o['pairs']}) found at predicted overlap >= {o['threshold']:g}, with {at['false_positives']} wrong "
             "ones. Ranked over all pairs, beside the keyframe encodings' cosine (appearance alone):", ""]
    rows = [["merged map", fmt(o.get("precision_at_recall_0.6")), fmt(o.get("recall_at_precision_0.95")),
             fmt(o.get("average_precision"))]]
    c = o.get("cosine")
    if c:
        rows.append(["encodings", fmt(c["precision_at_recall_0.6"]), fmt(c["recall_at_precision_0.95"]),
                     fmt(c["average_precision"])])
    return lines + [_md_table(["ranking", "precision at recall 0.6", "recall at precision 0.95", "AP"], rows), "",
                    "Ground truth and definitions: docs/place_recognition.md, docs/missions.md.", ""]


def write_report(run_dir: str | Path, metrics: dict | None = None, *, figures: bool = True) -> Path:
    """Write ``run_dir/report.md`` (and the figures unless ``figures=False``); returns its path."""
    run_dir = Path(run_dir)
    if metrics is None:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    made = _figures(run_dir, metrics) if figures else {k: f for k, f in zip(
        ("before", "after", "bandwidth", "keyframes"), FIGURES) if (run_dir / f).is_file()}
    models = metrics.get("models", {})
    lines = [f"# Mission `{metrics.get('mission')}` ({metrics.get('mode')})", ""]
    if metrics.get("interrupted"):
        lines += ["**Interrupted**: the numbers below cover what was produced before the stop.", ""]
    lines += [f"Scene `{metrics.get('scene')}`, seed {metrics.get('seed')}, {len(metrics.get('agents', {}))} agents, "
              f"{fmt(metrics.get('frames_per_agent'))} frames each, {fmt(metrics.get('sim_duration_s'))} s of "
              "simulation time.", "",
              "Models: " + ", ".join(f"{k} = `{v}`" for k, v in models.items() if v is not None and k != "encoder_fallback_reason"),
              ""]
    if models.get("encoder_fallback_reason"):
        lines += [f"> Note: {models['encoder_fallback_reason']}.", ""]
    lines += ["## Summary", "", _md_table(["metric", "value"], [[k, fmt(f(metrics))] for k, f in SUMMARY_KEYS]), ""]
    lines += ["## Agents", "", metrics_table(metrics), ""]
    lines += ["## Submap alignment", ""]
    if metrics.get("pairs"):
        lines += [f"Reference submap: `{metrics.get('reference')}`; merged: "
                  f"{', '.join(f'`{n}`' for n in metrics.get('merged', [])) or 'none'}.", "", pairs_table(metrics), "",
                  "Errors at the matched keyframe pair; the all-KF fit column also counts both agents' "
                  "drift (docs/metrics.md).", ""]
        pg = metrics.get("pose_graph")
        if pg:
            n = pg.get("n_edges", {})
            lines += [f"Pose graph: {n.get('odom', 0)} odometry, {n.get('inter', 0)} inter-agent, "
                      f"{n.get('loop', 0)} loop edges ({n.get('rejected', 0)} rejected); largest keyframe move "
                      + ", ".join(f"`{k}` {100 * v:.1f} cm" for k, v in (pg.get("max_moved_m") or {}).items()) + ".", ""]
    else:
        lines += [str(metrics.get("merge_note") or "No submap pairs were aligned."), ""]
    if metrics.get("pending"):
        lines += ["Not merged: " + "; ".join(f"`{k}`: {v}" for k, v in metrics["pending"].items()), ""]
    lines += _overlap_lines(metrics.get("overlaps") or {})
    lines += ["## Figures", ""]
    captions = {"before": "Top view before alignment: each agent alone, SE(3)-aligned to its own ground truth",
                "after": "Top view after alignment: merged keyframes in the global map, one SE(3) fit",
                "bandwidth": "Bandwidth per link (KB/s, simulation time)",
                "keyframes": "Rendered (top) vs real (bottom) keyframes"}
    for k, f in made.items():
        lines += [f"![{captions[k]}]({f})", "", f"*{captions[k]}.*", ""]
    t = metrics.get("timing", {})
    if t:
        lines += ["## Timing (wall clock)", "",
                  _md_table(["stage", "value"], [[k, fmt(v)] for k, v in t.items() if not isinstance(v, dict)] +
                            [[f"frames/s {k}", fmt(v)] for k, v in (t.get("frames_per_s") or {}).items()]), ""]
    lines += ["Files: `metrics.json` (schema in docs/missions.md), `mission.yaml` (resolved), `agents/<name>/`, "
              "`global_map.ply`, `global/agent_<i>.txt`, `recording.rrd` (open with `rerun recording.rrd`).", ""]
    p = run_dir / "report.md"
    p.write_text("\n".join(lines))
    return p


def parse_report_numbers(path: str | Path) -> dict[str, str]:
    """The Summary table of a report.md back as {metric: text} (used by tests and tools)."""
    text = Path(path).read_text()
    out, on = {}, False
    for ln in text.splitlines():
        if ln.startswith("## "):
            on = ln.strip() == "## Summary"
            continue
        if on and ln.startswith("| ") and not ln.startswith("| metric"):
            cells = [c.strip() for c in ln.strip("|").split("|")]
            if len(cells) == 2:
                out[cells[0]] = cells[1]
    return out
