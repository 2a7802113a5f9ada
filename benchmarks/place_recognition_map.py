"""The place-recognition benchmark's pairs scored from a merged map (``--map`` / ``--map-run``
of benchmarks/place_recognition.py; docs/place_recognition.md "Overlaps from the merged map").

The benchmark's routes (the same profiles planned together with the same seed over the same
duration) are run as a deterministic mission: three SLAM agents, the server's alignment and
merge. Each benchmark keyframe (one per ``kf_dt`` of each agent) then gets the pose the merged
map gives it (the agent's tracked pose, moved into the reference frame by the correction of
its nearest keyframe, as ``GlobalMap.trajectories(every_frame=True)`` does) and the depth the
server has for it (rendered from the agent's submap, opacity >= 0.7, depth >= 0.3 m, as
``server.submap.Submap.keyframe_depth``), and every pair is scored by the overlap those
predict (server/overlap.py with the default ``OverlapConfig``). Pairs of an agent that was not
merged score 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def routes_mission(scene: str, profiles: list[str], duration: float, seed: int) -> dict:
    """The benchmark's routes as a mission dict (cgsim.mission.load_mission)."""
    return {"name": f"place-recognition-routes-{scene}", "scene": scene, "seed": int(seed),
            "description": f"{scene}: the place-recognition benchmark's routes ({', '.join(profiles)})",
            # the world plans duration + 0.5 s, as render_covisibility_sequence does
            "duration_s": float(duration), "fps": 10,
            "camera": {"width": 160, "height": 120, "fovy_deg": 60},
            "agents": [{"name": f"agent_{i}", "profile": p} for i, p in enumerate(profiles)],
            "network": {"default": {"latency_s": 0.02, "jitter_s": 0.005, "bandwidth_bps": 10.0e6}},
            "models": {"depth": "simulated", "encoder": "vlad", "view_alignment": "geometric"},
            "record": False}


def run_routes(out: Path, scene: str, profiles: list[str], duration: float, seed: int) -> Path:
    from cgsim.mission import load_mission
    from cgsim.mission.deterministic import run_mission

    r = run_mission(load_mission(routes_mission(scene, profiles, duration, seed)), out, progress=True,
                    report=False, record=False)
    return Path(r.run_dir)


def check_run(run_dir: Path, scene: str, profiles: list[str], duration: float, seed: int) -> None:
    """Refuse a run folder whose mission is not the benchmark's routes (its keyframes would not be ours)."""
    from cgsim.mission import load_mission

    p = Path(run_dir) / "mission.yaml"
    if not p.is_file():
        raise SystemExit(f"--map-run {run_dir}: no mission.yaml (not a cgsim run folder)")
    m = load_mission(p)
    got = (m.scene, [a.profile for a in m.agents], float(m.duration_s), int(m.seed), float(m.fps),
           [a.name for a in m.agents], [(m.agent_camera(i).width, m.agent_camera(i).height, m.agent_camera(i).fovy_deg)
                                        for i in range(len(m.agents))])
    want = (scene, list(profiles), float(duration), int(seed), 10.0, [f"agent_{i}" for i in range(len(profiles))],
            [(160, 120, 60.0)] * len(profiles))
    if got[:2] != want[:2] or got[3:] != want[3:] or got[2] < want[2]:
        raise SystemExit(f"--map-run {run_dir}: its mission (scene, profiles, duration, seed, fps, agent names, "
                         f"cameras) = {got} is not the benchmark's {want}")


def map_overlap_matrix(run_dir: Path, agent: np.ndarray, kf_dt: float, intr) -> tuple[np.ndarray, dict]:
    """Predicted overlap [n, n] of the benchmark keyframes from the run's merged map; ``intr``:
    the missions' camera (a CameraIntrinsics, 160x120 as check_run requires)."""
    import json

    from cgsim.datasets import read_tum_trajectory
    from cgsim.geometry import se3_inverse
    from cgsim.models.covisibility import symmetric_covisibility_matrix
    from cgsim.splat.ply import read_ply
    from server.align_config import OverlapConfig
    from server.submap import MIN_DEPTH_M, render_depth

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    files = summary.get("agent_files", {})
    n = len(agent)
    T = np.tile(np.eye(4), (n, 1, 1))
    D = np.zeros((n, intr.height, intr.width), np.float32)
    merged = np.zeros(n, bool)
    for a in np.unique(agent):
        name = f"agent_{a}"
        if name not in files:
            continue
        tg, Tg = read_tum_trajectory(run_dir / files[name])                       # keyframes, reference frame
        tk, Tk = read_tum_trajectory(run_dir / "agents" / name / "keyframes.txt")  # keyframes, submap frame
        tf, Tf = read_tum_trajectory(run_dir / "agents" / name / "trajectory.txt")
        if not np.allclose(tg, tk):
            raise SystemExit(f"{run_dir}: {files[name]} and agents/{name}/keyframes.txt have different stamps")
        g = read_ply(run_dir / "agents" / name / "map.ply")
        for k, i in enumerate(np.flatnonzero(agent == a)):
            f = int(np.argmin(np.abs(tf - k * kf_dt)))
            if abs(tf[f] - k * kf_dt) > 1e-6:
                raise SystemExit(f"{run_dir}: agent {name} has no frame at {k * kf_dt:.3f} s")
            m = int(np.argmin(np.abs(tk - tf[f])))
            T[i] = Tg[m] @ se3_inverse(Tk[m]) @ Tf[f]
            d = render_depth(g, Tf[f], intr)  # as the server renders a keyframe's depth
            d[~np.isfinite(d) | (d < MIN_DEPTH_M)] = 0.0
            D[i] = d
            merged[i] = True
    # the run's own overlap settings (its merge's summary), else the defaults
    from agents.config import from_dict

    oc = from_dict(OverlapConfig, (summary.get("align_config") or {}).get("overlap") or {})
    M = symmetric_covisibility_matrix(T, D, intr, T, D, intr, rel_tol=oc.rel_tol, abs_tol=oc.abs_tol_m, stride=oc.stride,
                                      facing=oc.facing)
    M[~merged] = 0.0
    M[:, ~merged] = 0.0
    mp = run_dir / "metrics.json"
    metrics = json.loads(mp.read_text()) if mp.is_file() else {}
    info = {"run": str(run_dir), "merged": sorted(files), "overlap_config": oc.to_dict(),
            "global_ate_rmse_m": metrics.get("global_ate_rmse_m"),
            "mission_overlaps": metrics.get("overlaps")}
    return M, info
