"""Score a run folder from its files alone: no re-simulation, no agents, no server.

    metrics = score_run("runs/tiny")          # what ``cgsim eval runs/tiny`` prints

Inputs (all written by a mission run, docs/missions.md): ``agents/<name>/{trajectory.txt,
keyframes.txt, map.ply, keyframes.npz, imu0/data.csv}`` (the IMU one optional: older runs lack
it), ``gt/<name>.txt`` and ``gt/<name>_keyframes.npz``
(ground truth saved at run time), ``global/agent_<i>.txt`` + ``summary.json`` + ``pairs.json``
(the server's merge), and ``run.json`` (facts of the run that files cannot give back: bytes
on the wire, timings, models). The result is the metrics.json dict.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from cgsim import jsonio

__all__ = ["score_run", "score_agent", "score_global", "load_run_facts", "WALL_CLOCK_KEYS", "strip_wall_clock"]

WALL_CLOCK_KEYS = frozenset({"wall_seconds", "fps", "slam_seconds", "encode_seconds", "seconds", "timing",
                             "peak_rss_mib", "wall_seconds_before_scoring", "frames_per_s", "report_s",
                             "recording_s", "scoring_s", "pair_seconds_total"})
"""Keys whose values depend on the machine's speed (left out when comparing two runs)."""


def strip_wall_clock(d):
    """``d`` without the wall-clock keys (recursively), and without pair ``seconds``."""
    if isinstance(d, dict):
        return {k: strip_wall_clock(v) for k, v in d.items() if k not in WALL_CLOCK_KEYS and k != "seconds"}
    if isinstance(d, list):
        return [strip_wall_clock(x) for x in d]
    return d


def load_run_facts(run_dir: str | Path) -> dict:
    p = Path(run_dir) / "run.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: not a cgsim run folder (run.json missing)")
    try:
        facts = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: not readable JSON ({exc})") from None
    if not isinstance(facts, dict) or not isinstance(facts.get("agents"), dict) or not facts["agents"]:
        raise ValueError(f"{p}: not a cgsim run.json (expected a mapping with a non-empty 'agents' mapping)")
    for n, af in facts["agents"].items():
        if not isinstance(af, dict) or not isinstance(af.get("camera"), dict):
            raise ValueError(f"{p}: agents.{n} has no 'camera' mapping")
    return facts


#: The per-agent scores cgsim eval must not replace by a missing value.
_SCORES = ("ate_rmse_m", "ate_rmse_sim3_m", "ate_rmse_origin_m", "psnr_db", "ssim", "depth_l1")


class IncompleteRescore(ValueError):
    """``cgsim eval`` could not score everything the old metrics.json scored; it is left alone."""


def _nan() -> float:
    return float("nan")


def _associate_exact(t_est, t_ref, tol=1e-4):
    """Index pairs of equal stamps (the run writes the same frame times on both sides)."""
    j = np.searchsorted(t_ref, t_est)
    j = np.clip(j, 0, len(t_ref) - 1)
    jm = np.clip(j - 1, 0, len(t_ref) - 1)
    pick = np.where(np.abs(t_ref[jm] - t_est) < np.abs(t_ref[j] - t_est), jm, j)
    ok = np.abs(t_ref[pick] - t_est) <= tol
    return np.nonzero(ok)[0], pick[ok]


def _render_scores(map_path: Path, T_kf: np.ndarray, rgb: np.ndarray, gt_depth: np.ndarray | None,
                   cam: dict) -> dict:
    import torch

    from cgsim.eval import depth_l1, psnr, ssim
    from cgsim.splat.gaussian_map import GaussianMap
    from cgsim.splat.rasterize import render

    if len(T_kf) == 0 or not map_path.is_file():
        return {"psnr_db": _nan(), "ssim": _nan(), "depth_l1": _nan()}
    g = GaussianMap.from_ply(map_path)
    if len(g) == 0:
        return {"psnr_db": _nan(), "ssim": _nan(), "depth_l1": _nan()}
    K = np.asarray(cam["K"], dtype=np.float64)
    ps, ss, dl = [], [], []
    with torch.no_grad():
        for i, T in enumerate(T_kf):
            out = render(g, T, K, int(cam["width"]), int(cam["height"]))
            img = out.color.clamp(0, 1).cpu().numpy().astype(np.float64)
            ref = rgb[i].astype(np.float64) / 255.0
            ps.append(psnr(img, ref))
            ss.append(ssim(img, ref))
            if gt_depth is not None and i < len(gt_depth):
                d = out.depth.cpu().numpy().astype(np.float64)
                gd = gt_depth[i].astype(np.float64)
                m = (gd > 0) & (out.opacity.cpu().numpy() > 0.5)
                if m.sum() > 0:
                    dl.append(float(depth_l1(d, gd, m)))
    return {"psnr_db": float(np.mean(ps)), "ssim": float(np.mean(ss)),
            "depth_l1": float(np.mean(dl)) if dl else _nan()}


def _imu_scale(d: Path, t: np.ndarray, T: np.ndarray, cam: dict) -> dict | None:
    """The IMU scale check (cgsim.eval.imu_scale) of agents/<name>'s trajectory against the IMU it
    received (agents/<name>/imu0/data.csv); None for runs that did not keep it (older ones, no gyro)."""
    from cgsim.datasets import read_euroc_imu
    from cgsim.eval import camera_stamps_to_imu_clock, imu_scale_check

    f = d / "imu0" / "data.csv"
    if not f.is_file() or "T_cam_imu" not in cam:
        return None
    try:
        imu = read_euroc_imu(f)
        # realism: stamps on the camera clock; plus the world's Kalibr offset where one was set
        t_imu = camera_stamps_to_imu_clock(t, cam.get("time_sync"), float(cam.get("time_offset_s") or 0.0))
        if imu.t[0] > t_imu[0] + 1e-3 or imu.t[-1] < t_imu[-1] - 1e-3:
            return {"error": f"{f} covers {imu.t[0]:.3f}-{imu.t[-1]:.3f} s, the trajectory "
                             f"{t_imu[0]:.3f}-{t_imu[-1]:.3f} s: truncated or not this run's"}
        return imu_scale_check(t_imu, T, imu, np.asarray(cam["T_cam_imu"], dtype=np.float64)).to_dict()
    except Exception as e:  # a short run, a damaged file: say so, keep the other metrics
        return {"error": f"{type(e).__name__}: {e}"}


def score_agent(run_dir: str | Path, name: str, cam: dict) -> dict:
    """Single-agent metrics of agents/<name> against gt/<name>: ATE (SE(3), Sim(3), origin),
    RPE (1 frame), PSNR / SSIM / depth L1 of the final map rendered at the keyframes, and the
    IMU scale check when the run kept the agent's IMU (``imu_scale``; no ground truth used)."""
    from cgsim.datasets import read_tum_trajectory
    from cgsim.eval import ate, rpe, trajectory_diagnostics

    run_dir = Path(run_dir)
    d = run_dir / "agents" / name
    out: dict = {}
    t, T = read_tum_trajectory(d / "trajectory.txt")
    out["frames"] = int(len(t))
    tk, Tk = read_tum_trajectory(d / "keyframes.txt") if (d / "keyframes.txt").stat().st_size > 0 else \
        (np.zeros(0), np.zeros((0, 4, 4)))
    out["keyframes"] = int(len(tk))
    out["imu_scale"] = _imu_scale(d, t, T, cam)
    gt_file = run_dir / "gt" / f"{name}.txt"
    missing: list[str] = []  # what could not be scored, and why: out["not_scored"] (rescore_run reads it)
    if not gt_file.is_file():
        missing.append(f"gt/{name}.txt is missing: no ATE / RPE")
    elif len(t) < 3:
        missing.append(f"agents/{name}/trajectory.txt has {len(t)} poses: no ATE / RPE")
    if gt_file.is_file() and len(t) >= 3:
        tg, Tg = read_tum_trajectory(gt_file)
        ie, ig = _associate_exact(t, tg)
        if len(ie) >= 3:
            Te, Tr = T[ie], Tg[ig]
            out["ate_rmse_m"] = float(ate(Te, Tr, align="se3").rmse)
            r = ate(Te, Tr, align="sim3")
            out["ate_rmse_sim3_m"] = float(r.rmse)
            out["sim3_scale"] = float(r.scale)
            out["ate_rmse_origin_m"] = float(ate(Te, Tr, align="origin").rmse)
            rp = rpe(Te, Tr, delta=1)
            out["rpe"] = {"trans_rmse_m": float(rp.trans_rmse), "rot_rmse_deg": float(rp.rot_rmse_deg),
                          "delta_frames": 1}
            out.update(trajectory_diagnostics(Te, Tr))  # as a single-agent run's (z-up scenes)
    for k in ("ate_rmse_m", "ate_rmse_sim3_m", "ate_rmse_origin_m"):
        out.setdefault(k, _nan())
    out.setdefault("rpe", {"trans_rmse_m": _nan(), "rot_rmse_deg": _nan(), "delta_frames": 1})
    kz = _load_npz(d / "keyframes.npz", ("rgb", "index"))
    rgb = kz["rgb"]
    gt_depth = None
    gz_path = run_dir / "gt" / f"{name}_keyframes.npz"
    if gz_path.is_file():
        gz = _load_npz(gz_path, ("index", "depth"))
        if len(gz["index"]) == len(kz["index"]) and np.array_equal(gz["index"], kz["index"]):
            gt_depth = gz["depth"]
    if not (d / "map.ply").is_file():
        missing.append(f"agents/{name}/map.ply is missing: no PSNR / SSIM / depth L1")
    out.update(_render_scores(d / "map.ply", Tk, rgb, gt_depth, cam))
    if missing:
        out["not_scored"] = missing
    return out


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict:
    """The arrays ``keys`` of an .npz, or a ValueError naming the file (truncated, foreign)."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in keys}
    except FileNotFoundError:
        raise
    except Exception as exc:  # BadZipFile, EOFError, a missing key, a pickle refused
        raise ValueError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None


def _gaussian_count(path: Path) -> int:
    """Vertex count from a PLY header (no need to load the map)."""
    try:
        with open(path, "rb") as f:
            for _ in range(64):
                line = f.readline()
                if line.startswith(b"element vertex"):
                    return int(line.split()[2])
                if line.strip() == b"end_header":
                    break
    except OSError:
        pass
    return 0


def _pose_points(T: np.ndarray, length: float = 1.0) -> np.ndarray:
    c = T[:, :3, 3]
    pts = [c] + [c + length * T[:, :3, i] for i in range(3)]
    return np.concatenate(pts)


def _world_from_submap(T_sub_kf: np.ndarray, T_world_kf: np.ndarray) -> np.ndarray:
    """Rigid T_world_submap fitted to keyframe centres + axis tips (as server.submap does)."""
    from cgsim.geometry import umeyama_alignment

    if len(T_sub_kf) == 1:
        from cgsim.geometry import se3_inverse

        return T_world_kf[0] @ se3_inverse(T_sub_kf[0])
    return umeyama_alignment(_pose_points(T_sub_kf), _pose_points(T_world_kf), with_scale=False)


def _pose_error(T_est, T_gt) -> tuple[float, float]:
    from cgsim.geometry import so3_log

    dt = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    dr = float(np.rad2deg(np.linalg.norm(so3_log(T_est[:3, :3].T @ T_gt[:3, :3]))))
    return dt, dr


def _gt_at(run_dir: Path, name: str, t: np.ndarray):
    from cgsim.datasets import read_tum_trajectory

    p = run_dir / "gt" / f"{name}.txt"
    if not p.is_file():
        return None
    tg, Tg = read_tum_trajectory(p)
    ie, ig = _associate_exact(t, tg)
    if len(ie) != len(t):
        return None
    return Tg[ig]


def _keyframes(run_dir: Path, name: str):
    from cgsim.datasets import read_tum_trajectory

    kp = run_dir / "agents" / name / "keyframes.txt"
    if not kp.is_file() or kp.stat().st_size == 0:
        return None
    return read_tum_trajectory(kp)


def _gt_relative_origin(run_dir: Path, a: str, b: str):
    """Ground-truth T_Sa_Sb by the definition of the submap frames (each agent's first camera):
    Tgt_w_a0^-1 Tgt_w_b0, with the agents' own first keyframe poses taken into account."""
    ka, kb = _keyframes(run_dir, a), _keyframes(run_dir, b)
    if ka is None or kb is None:
        return None
    from cgsim.geometry import se3_inverse

    ga, gb = _gt_at(run_dir, a, ka[0][:1]), _gt_at(run_dir, b, kb[0][:1])
    if ga is None or gb is None:
        return None
    # T_Sa_Sb = T_Sa_ca0 Tgt_ca0_cb0 T_Sb_cb0^-1 (T_S_c0 is the identity when the first keyframe
    # is the first frame)
    return ka[1][0] @ se3_inverse(ga[0]) @ gb[0] @ se3_inverse(kb[1][0])


def _gt_relative_local(run_dir: Path, a: str, b: str, pair: dict):
    """(ground-truth T_Sa_Sb at the matched keyframe pair, t_a, t_b, T_Sb_cj) or None: the
    transform that gives the two matched cameras their true relative pose (docs/metrics.md)."""
    from cgsim.geometry import se3_inverse

    ka, kb = _keyframes(run_dir, a), _keyframes(run_dir, b)
    c = pair.get("candidate") or {}
    if ka is None or kb is None:
        return None
    ta, tb = pair.get("t_a"), pair.get("t_b")
    if ta is None or tb is None:  # older pairs.json: keyframe indices into the submaps
        if "i" not in c or "j" not in c or c["i"] >= len(ka[0]) or c["j"] >= len(kb[0]):
            return None
        ta, tb = float(ka[0][c["i"]]), float(kb[0][c["j"]])
    i, j = int(np.argmin(np.abs(ka[0] - ta))), int(np.argmin(np.abs(kb[0] - tb)))
    if abs(ka[0][i] - ta) > 1e-3 or abs(kb[0][j] - tb) > 1e-3:
        return None
    ga, gb = _gt_at(run_dir, a, ka[0][i:i + 1]), _gt_at(run_dir, b, kb[0][j:j + 1])
    if ga is None or gb is None:
        return None
    return (ka[1][i] @ se3_inverse(ga[0]) @ gb[0] @ se3_inverse(kb[1][j]), float(ta), float(tb), kb[1][j])


def score_global(run_dir: str | Path, names: list[str]) -> dict:
    """Pairs (with ground-truth alignment errors) and the global ATE of the merged map."""
    from cgsim.datasets import read_tum_trajectory
    from cgsim.eval import ate

    run_dir = Path(run_dir)
    out: dict = {"pairs": [], "global_ate_rmse_m": _nan(), "merged": [], "reference": None, "pending": {}}
    sp = run_dir / "summary.json"
    if not sp.is_file():
        out["merge_note"] = "no merge output (summary.json missing): uploads incomplete, merge off or interrupted"
        return out
    summary = json.loads(sp.read_text())
    out["reference"] = summary.get("reference")
    out["merged"] = list(summary.get("merged", []))
    out["pending"] = dict(summary.get("pending", {}))
    out["n_gaussians_global"] = int(summary.get("n_gaussians", 0))
    # ground-truth T_world_submap of every agent from its own keyframes
    T_wS: dict[str, np.ndarray] = {}
    for n in names:
        kp = run_dir / "agents" / n / "keyframes.txt"
        if not kp.is_file() or kp.stat().st_size == 0:
            continue
        tk, Tk = read_tum_trajectory(kp)
        Tg = _gt_at(run_dir, n, tk)
        if Tg is not None and len(tk):
            T_wS[n] = _world_from_submap(Tk, Tg)
    pairs_path = run_dir / "pairs.json"
    raw = json.loads(pairs_path.read_text()) if pairs_path.is_file() else []
    from cgsim.geometry import se3_inverse

    for p in raw:
        d = {"a": p.get("a"), "b": p.get("b"), "merged": bool(p.get("merged")), "reason": p.get("reason", ""),
             "seconds": float(p.get("seconds", 0.0)), "n_candidates": int(p.get("n_candidates", 0)),
             "trans_err_m": _nan(), "rot_err_deg": _nan(), "error_definition": "local",
             "trans_err_local_m": _nan(), "rot_err_local_deg": _nan(),
             "trans_err_fit_m": _nan(), "rot_err_fit_deg": _nan(),
             "trans_err_origin_m": _nan(), "rot_err_origin_deg": _nan(),
             "depth_sensitivity_m": _nan() if p.get("depth_sensitivity_m") is None
             else float(p["depth_sensitivity_m"]),
             "rotation_std_deg": _nan() if p.get("rotation_std_deg") is None
             else float(p["rotation_std_deg"])}
        T_ab = p.get("T_a_b")
        if T_ab is not None and d["a"] in T_wS and d["b"] in T_wS:
            T_ab = np.asarray(T_ab, dtype=np.float64)
            gt = se3_inverse(T_wS[d["a"]]) @ T_wS[d["b"]]
            d["trans_err_fit_m"], d["rot_err_fit_deg"] = _pose_error(T_ab, gt)
            g0 = _gt_relative_origin(run_dir, d["a"], d["b"])
            if g0 is not None:
                d["trans_err_origin_m"], d["rot_err_origin_deg"] = _pose_error(T_ab, g0)
            gl = _gt_relative_local(run_dir, d["a"], d["b"], p)
            if gl is not None:
                # translation error where the data are: the matched camera of b placed in a's frame
                # (a rotation error then costs no lever arm to a far-away submap origin)
                Tbj = gl[3]
                d["trans_err_local_m"], d["rot_err_local_deg"] = _pose_error(T_ab @ Tbj, gl[0] @ Tbj)
                d["matched_t"] = [gl[1], gl[2]]
            d["trans_err_m"], d["rot_err_deg"] = d["trans_err_local_m"], d["rot_err_local_deg"]
        d["stages"] = [{"name": s.get("name"), "seconds": s.get("seconds"),
                        "trans_err_fit_m": s.get("trans_err_m"), "rot_err_fit_deg": s.get("rot_err_deg")}
                       for s in p.get("stages", [])]
        out["pairs"].append(d)
    if summary.get("pose_graph"):
        out["pose_graph"] = summary["pose_graph"]
    ac = summary.get("align_config") or {}
    out["align"] = {"pose_graph": bool(ac.get("pose_graph", False)), "loop_closure": bool(ac.get("loop_closure", False)),
                    "init": ac.get("init")}
    # global ATE: every merged agent's keyframes in the reference frame, one SE(3) alignment
    est, ref, per = [], [], {}
    for n, rel in summary.get("agent_files", {}).items():
        f = run_dir / rel
        if not f.is_file() or f.stat().st_size == 0:
            continue
        t, T = read_tum_trajectory(f)
        Tg = _gt_at(run_dir, n, t)
        if Tg is None:
            continue
        est.append(T)
        ref.append(Tg)
        per[n] = len(t)
    if est and sum(len(e) for e in est) >= 3:
        r = ate(np.concatenate(est), np.concatenate(ref), align="se3")
        out["global_ate_rmse_m"] = float(r.rmse)
        out["global_ate_poses"] = int(len(r.errors))
        # per-agent error inside the global alignment
        i = 0
        out["global_ate_per_agent_m"] = {}
        for n, k in per.items():
            e = r.errors[i:i + k]
            out["global_ate_per_agent_m"][n] = float(np.sqrt(np.mean(e ** 2)))
            i += k
        out["global_T_align"] = np.asarray(r.T_align).tolist()
    return out


def _score_overlaps(run_dir: Path, names: list[str], facts: dict) -> dict:
    """The server's overlaps.csv against ground truth (cgsim/mission/overlap_score.py); a damaged
    file gives an error entry, not a failed scoring."""
    from cgsim.mission.overlap_score import COVISIBLE, score_overlaps

    thr = COVISIBLE
    sp = run_dir / "summary.json"
    if sp.is_file():
        try:
            thr = float(json.loads(sp.read_text())["align_config"]["overlap"]["threshold"])
        except (ValueError, KeyError, TypeError):
            pass  # an older run: the default cut
    try:
        return score_overlaps(run_dir, names, {n: facts["agents"][n]["camera"] for n in names}, threshold=thr)
    except (ValueError, OSError, KeyError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _agent_scale_bound(run_dir: Path, name: str, af: dict, m: dict, spec) -> dict | None:
    """``scale_bound`` of one mission agent (cgsim.eval.scale_observability.run_scale_bound):
    its ground truth gt/<name>.txt, the world's IMU noise (the mission's agent has
    ``imu_noise``), the simulated depth model's error parameters (mission ``models``) over the
    agent's depth calls, and its Sim(3) scale. None for runs that cannot say (no mission.yaml,
    no ground truth, no Sim(3) scale, a noise-free IMU); a reason on failure."""
    from cgsim.datasets import read_tum_trajectory
    from cgsim.eval.scale_observability import depth_error_of, run_scale_bound
    from cgsim.models.depth import get_depth_model
    from cgsim.types import ImuNoise

    gt_file = run_dir / "gt" / f"{name}.txt"
    scale = m.get("sim3_scale")
    if spec is None or not gt_file.is_file() or not isinstance(scale, float) or not math.isfinite(scale):
        return None
    agent = next((a for a in spec.agents if a.name == name), None)
    if agent is None or not agent.imu_noise:
        return None
    try:
        t, T = read_tum_trajectory(gt_file)
        nz = ImuNoise()
        # the mission's own depth model, built as its agents built it (only the two models that are
        # cheap to build and have a known error: a neural one's is not known)
        model = (get_depth_model(spec.models.depth, **dict(spec.models.depth_options))
                 if spec.models.depth in ("simulated", "oracle") else None)
        return run_scale_bound(t, T, accel_noise_density=nz.accel_noise_density,
                               gyro_noise_density=nz.gyro_noise_density, accel_random_walk=nz.accel_random_walk,
                               **depth_error_of(model), depth_calls=int(af.get("depth_calls") or 0),
                               sim3_scale=scale, imu_used=spec.models.motion_prior == "imu")
    except Exception as exc:  # scoring must not fail on it
        return {"error": f"{type(exc).__name__}: {exc}"}


def _run_spec(run_dir: Path):
    """The mission the run folder ran (mission.yaml), or None."""
    try:
        from cgsim.mission.spec import load_mission

        f = run_dir / "mission.yaml"
        return load_mission(f) if f.is_file() else None
    except Exception:  # an older or edited run: no scale bound, nothing else lost
        return None


def score_run(run_dir: str | Path) -> dict:
    """The full metrics.json dict of a run folder (schema in docs/missions.md)."""
    run_dir = Path(run_dir)
    facts = load_run_facts(run_dir)
    names = list(facts.get("agents", {}))
    spec = _run_spec(run_dir)
    metrics: dict = {"schema": "cgsim.mission.metrics/1", "mission": facts.get("mission"),
                     "mode": facts.get("mode"), "seed": facts.get("seed"), "scene": facts.get("scene"),
                     "interrupted": bool(facts.get("interrupted", False)), "models": facts.get("models", {}),
                     "agents": {}}
    for n in names:
        af = facts["agents"][n]
        try:
            m = score_agent(run_dir, n, af["camera"])
        except FileNotFoundError as exc:
            m = {"error": f"missing output: {exc}"}
        except ValueError as exc:  # a damaged file (the message names it): the other agents still score
            m = {"error": str(exc)}
        m["gaussians"] = _gaussian_count(run_dir / "agents" / n / "map.ply")
        for k in ("fps", "slam_seconds", "bytes_up", "bytes_down", "bytes_up_per_s", "bytes_down_per_s",
                  "encodings_sent", "remote_encodings", "dynamic_matches", "forced_keyframes", "submap_bytes",
                  "uploaded", "upload_sim_seconds", "upload_retries", "depth_calls", "bytes_up_exploration",
                  "bytes_up_exploration_per_s", "bytes_up_exploration_by_type", "pose_updates_sent",
                  "pose_updates_received", "depth_on_server", "depth_replies", "depth_timeouts",
                  "depth_wait_median_s", "depth_wait_max_s"):
            if k in af:
                m[k] = af[k]
        if "error" not in m:
            m["scale_bound"] = _agent_scale_bound(run_dir, n, af, m, spec)
        metrics["agents"][n] = m
    g = score_global(run_dir, names)
    metrics.update(g)
    metrics["overlaps"] = _score_overlaps(run_dir, names, facts)
    ok = [m["ate_rmse_m"] for m in metrics["agents"].values() if isinstance(m.get("ate_rmse_m"), float)
          and math.isfinite(m["ate_rmse_m"])]
    metrics["mean_agent_ate_rmse_m"] = float(np.mean(ok)) if ok else _nan()
    metrics["bytes_up_total"] = int(sum(int(m.get("bytes_up", 0)) for m in metrics["agents"].values()))
    metrics["bytes_down_total"] = int(sum(int(m.get("bytes_down", 0)) for m in metrics["agents"].values()))
    metrics["server"] = facts.get("server", {})
    metrics["timing"] = facts.get("timing", {})
    metrics["peak_rss_mib"] = facts.get("peak_rss_mib")
    metrics["sim_duration_s"] = facts.get("sim_duration_s")
    metrics["frames_per_agent"] = facts.get("frames_per_agent")
    return metrics


def rescore_run(run_dir: str | Path, *, write: bool = True, report: bool = True, force: bool = False) -> dict:
    """Re-score a run folder (``cgsim eval``): the metrics from its files, the run's own
    wall-clock numbers kept from the old metrics.json; optionally rewrite metrics.json and
    report.md. When a file the scores need is gone or damaged (an agent's ``not_scored`` or
    ``error``), an existing metrics.json is not overwritten (IncompleteRescore) unless ``force``."""
    run_dir = Path(run_dir)
    metrics = score_run(run_dir)
    old_p = run_dir / "metrics.json"
    old = {}
    if old_p.is_file():
        try:
            old = json.loads(old_p.read_text())
        except ValueError:
            old = {}
        old = old if isinstance(old, dict) else {}
        for k in ("wall_seconds", "peak_rss_mib", "interrupted"):
            if k in old:
                metrics[k] = old[k]
        if isinstance(old.get("timing"), dict):
            metrics["timing"] = {**old["timing"], **metrics.get("timing", {})}
    metrics["rescored"] = True
    old_agents = old.get("agents") if isinstance(old.get("agents"), dict) else {}

    def finite(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    # a score the old metrics.json had and these files can no longer give (older metrics.json
    # files have no not_scored: comparing the numbers themselves holds for them too)
    problems = []
    for n, m in metrics["agents"].items():
        o = old_agents.get(n) if isinstance(old_agents.get(n), dict) else {}
        lost = [k for k in _SCORES if finite(o.get(k)) and not finite(m.get(k))]
        if lost:
            why = ([m["error"]] if "error" in m else []) + list(m.get("not_scored", []))
            problems.append(f"{n}: {', '.join(lost)} lost" + (f" ({'; '.join(why)})" if why else ""))
    if finite(old.get("global_ate_rmse_m")) and not finite(metrics.get("global_ate_rmse_m")):
        problems.append("global_ate_rmse_m lost (global/ or gt/ files)")
    if write and problems and not force:
        # the files lost something the old scores came from: keep those, say what is missing
        raise IncompleteRescore(f"{run_dir}: cannot score everything ({'; '.join(problems)}); metrics.json "
                                "and report.md are left unchanged (--force writes the incomplete scores)")
    if write:
        old_p.write_text(jsonio.dumps(metrics, indent=1))
        if report:
            from cgsim.mission.report import write_report

            write_report(run_dir, metrics)
    return metrics
