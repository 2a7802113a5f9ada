"""recording.rrd of a run folder (rerun-sdk 0.41, offline: ``rr.RecordingStream(...).save(path)``).

Everything is drawn in the simulator's world frame (z up), each agent's estimate brought there
with its own SE(3) fit to ground truth, the merged map with the global fit:

    world/gt/<agent>                LineStrips3D  ground-truth trajectory (static)
    world/agents/<agent>/trajectory LineStrips3D  estimate, growing over the ``time`` timeline
    world/agents/<agent>/camera     Transform3D + Pinhole + Image  keyframe frustum and image
    world/agents/<agent>/map        Points3D      the agent's Gaussians (centres, colours)
    world/merge/global_map          Points3D      the merged global map (at the end)
    world/merge/<agent>             LineStrips3D  merged keyframe trajectories
    world/merge/overlaps            LineStrips3D  the strongest cross-agent overlaps (overlaps.csv):
                                                  a segment between the two keyframes' cameras
    log                             TextLog       pair alignment outcomes

Open with ``rerun recording.rrd``; check with ``rerun rrd verify recording.rrd``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["write_recording", "AGENT_COLORS"]

AGENT_COLORS = [(230, 120, 20), (30, 140, 230), (40, 180, 90), (200, 50, 160), (150, 110, 60), (120, 120, 220)]


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    from cgsim.geometry import quat_wxyz_to_xyzw, rotmat_to_quat

    return np.asarray(quat_wxyz_to_xyzw(rotmat_to_quat(R)), dtype=np.float64)


def _points(path: Path, T: np.ndarray | None, max_points: int = 200_000):
    from cgsim.splat.gaussian_map import GaussianMap

    g = GaussianMap.from_ply(path)
    if len(g) == 0:
        return None, None
    pts = g.means.detach().numpy().astype(np.float64)
    col = np.clip(g.colors.detach().numpy(), 0, 1)
    keep = g.opacities.detach().numpy() > 0.3
    pts, col = pts[keep], col[keep]
    if len(pts) > max_points:
        idx = np.linspace(0, len(pts) - 1, max_points).astype(int)
        pts, col = pts[idx], col[idx]
    if T is not None:
        T = np.asarray(T, dtype=np.float64)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    return pts, (col * 255).astype(np.uint8)


def _overlap_segments(run_dir: Path, summary: dict, positions: dict, max_segments: int = 2000):
    """Camera-to-camera segments of the strongest overlapping pairs of overlaps.csv (at most
    ``max_segments``, coloured from yellow at the cut to red at full overlap), or None."""
    from server.overlap import OverlapFileError, read_overlaps, stamp_key

    info = summary.get("overlaps")
    path = run_dir / "overlaps.csv"
    if not isinstance(info, dict) or "error" in info or not path.is_file():
        return None
    try:
        g = read_overlaps(path)
    except OverlapFileError:
        return None  # the scoring names the damage; the recording just leaves the graph out
    thr = float(info.get("threshold", 0.3))
    strips, colors = [], []
    for a, ta, b, tb, o in zip(g.agent_a, g.t_a, g.agent_b, g.t_b, g.overlap):
        if o < thr or len(strips) >= max_segments:
            break  # rows are largest first
        pa, pb = positions.get(a, {}).get(stamp_key(ta)), positions.get(b, {}).get(stamp_key(tb))
        if pa is not None and pb is not None:
            strips.append(np.stack([pa, pb]))
            k = (o - thr) / max(1.0 - thr, 1e-9)
            colors.append((255, int(220 * (1 - k)), 40))
    return (strips, colors) if strips else None


def write_recording(run_dir: str | Path, path: str | Path | None = None, metrics: dict | None = None) -> Path:
    """Write the recording of ``run_dir`` (default ``run_dir/recording.rrd``); returns its path.

    ``metrics``: the run's metrics (default: read metrics.json) for the global alignment."""
    import rerun as rr

    from cgsim.datasets import read_tum_trajectory
    from cgsim.eval import align_trajectory, apply_alignment
    from server.overlap import stamp_key

    run_dir = Path(run_dir)
    path = Path(path or run_dir / "recording.rrd")
    facts = json.loads((run_dir / "run.json").read_text())
    metrics_p = run_dir / "metrics.json"
    rec = rr.RecordingStream("cgsim-mission", recording_id=f"{facts.get('mission')}-{facts.get('seed')}")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for i, (name, af) in enumerate(facts.get("agents", {}).items()):
        color = AGENT_COLORS[i % len(AGENT_COLORS)]
        d = run_dir / "agents" / name
        gp = run_dir / "gt" / f"{name}.txt"
        if not (d / "trajectory.txt").is_file():
            continue
        t, T = read_tum_trajectory(d / "trajectory.txt")
        S = np.eye(4)
        if gp.is_file():
            tg, Tg = read_tum_trajectory(gp)
            rec.log(f"world/gt/{name}", rr.LineStrips3D([Tg[:, :3, 3]], colors=[[90, 90, 90]]), static=True)
            m = min(len(T), len(Tg))
            if m >= 3:
                _, S, _ = align_trajectory(T[:m], Tg[:m], "se3")
        Ta = apply_alignment(T, S) if len(T) else T
        cam = af["camera"]
        K = np.asarray(cam["K"], dtype=np.float64)
        kz = np.load(d / "keyframes.npz") if (d / "keyframes.npz").is_file() else None
        kf_t = {} if kz is None else {round(float(x), 6): j for j, x in enumerate(kz["t"])}
        _, Tk = read_tum_trajectory(d / "keyframes.txt") if (d / "keyframes.txt").stat().st_size else (None, None)
        Tka = apply_alignment(Tk, S) if Tk is not None and len(Tk) else None
        rec.log(f"world/agents/{name}/camera/image",
                rr.Pinhole(image_from_camera=K, width=int(cam["width"]), height=int(cam["height"]),
                           image_plane_distance=0.15), static=True)
        for j in range(len(Ta)):
            rec.set_time("time", duration=float(t[j]))
            rec.log(f"world/agents/{name}/trajectory", rr.LineStrips3D([Ta[: j + 1, :3, 3]], colors=[color]))
            kj = kf_t.get(round(float(t[j]), 6))
            if kj is not None and Tka is not None and kj < len(Tka):
                P = Tka[kj]
                rec.log(f"world/agents/{name}/camera",
                        rr.Transform3D(translation=P[:3, 3], quaternion=rr.Quaternion(xyzw=_quat_xyzw(P[:3, :3]))))
                rec.log(f"world/agents/{name}/camera/image", rr.Image(kz["rgb"][kj]).compress(jpeg_quality=85))
        if (d / "map.ply").is_file():
            pts, col = _points(d / "map.ply", S)
            if pts is not None:
                rec.set_time("time", duration=float(t[-1]) if len(t) else 0.0)
                rec.log(f"world/agents/{name}/map", rr.Points3D(pts, colors=col, radii=0.01))
    # the merge
    end = float(facts.get("sim_end_s") or facts.get("sim_duration_s") or 0.0)
    rec.set_time("time", duration=end)
    if metrics is None:
        metrics = json.loads(metrics_p.read_text()) if metrics_p.is_file() else {}
    T_align = metrics.get("global_T_align")
    summary_p = run_dir / "summary.json"
    if summary_p.is_file() and (run_dir / "global_map.ply").is_file():
        S = None if T_align is None else np.asarray(T_align, dtype=np.float64)
        pts, col = _points(run_dir / "global_map.ply", S)
        if pts is not None:
            rec.log("world/merge/global_map", rr.Points3D(pts, colors=col, radii=0.01))
        summary = json.loads(summary_p.read_text())
        names = list(facts.get("agents", {}))
        merged_t: dict = {}
        for n, rel in summary.get("agent_files", {}).items():
            f = run_dir / rel
            if f.is_file() and f.stat().st_size:
                tm, Tm = read_tum_trajectory(f)
                if S is not None:
                    Tm = apply_alignment(Tm, S)
                c = AGENT_COLORS[names.index(n) % len(AGENT_COLORS)] if n in names else (255, 255, 255)
                rec.log(f"world/merge/{n}", rr.LineStrips3D([Tm[:, :3, 3]], colors=[c]))
                merged_t[n] = {stamp_key(x): p for x, p in zip(tm, Tm[:, :3, 3])}
        seg = _overlap_segments(run_dir, summary, merged_t)
        if seg is not None:
            rec.log("world/merge/overlaps", rr.LineStrips3D(seg[0], colors=seg[1], radii=0.003))
    for p in metrics.get("pairs", []):
        rec.log("log", rr.TextLog(f"pair {p['a']} <- {p['b']}: merged={p['merged']} "
                                  f"trans_err={p.get('trans_err_m')} m rot_err={p.get('rot_err_deg')} deg "
                                  f"{p.get('reason') or ''}"))
    rec.flush()
    # Release the file sink so the recording is complete on disk before anyone verifies it.
    try:
        rec.disconnect()
    except Exception:  # pragma: no cover - older/newer SDKs
        pass
    return path
