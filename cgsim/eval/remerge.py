"""Re-run the server's alignment and merge on a finished run folder, offline.

    out = remerge_run("runs/apartment-two-agents", "/tmp/rm", AlignConfig(pose_graph=False))
    metrics = score_run(out)        # cgsim.mission.rescore

A run folder keeps every agent's final keyframes (``agents/<name>/keyframes.{txt,npz}``), its
map (``map.ply``) and ground truth (``gt/``), so the server's submaps can be rebuilt from it
without re-simulating: this is how the alignment ablations (pose graph on / off, stages) are
measured on the same agents' outputs. Differences from the live server: the Gaussians come
from ``map.ply`` (full precision, not the wire's compact encoding) and the keyframe
encodings are the live run's (``keyframes.npz`` ``encodings``, float32 before the wire's int8
quantisation, so candidate scores can differ from the live server's in the last bits). Older run
folders without them get encodings recomputed from the keyframe images with the run's encoder
*as it is now* (the tiny-image fallback when it cannot be loaded): if the encoder or its codebook
changed since the run, their candidate pairs, hence the alignment, differ from the live run's.
Submaps are added in the live run's arrival order (``summary.json``: reference first,
then merged, then pending), else in agent order.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["load_run_submaps", "remerge_run"]


def _encoder(facts: dict):
    models = facts.get("models", {})
    used = models.get("encoder") or "vlad"
    try:
        from cgsim.models.encoder import get_encoder

        return get_encoder(used)
    except (ValueError, FileNotFoundError, OSError, KeyError):
        from cgsim.mission.deterministic import TinyImageEncoder

        return TinyImageEncoder()


def load_run_submaps(run_dir: str | Path, with_gt: bool = True) -> list:
    """server.submap.Submap per agent of a run folder, in the live run's arrival order."""
    from cgsim.datasets import read_tum_trajectory
    from cgsim.splat.gaussian_map import GaussianMap
    from cgsim.types import CameraIntrinsics
    from server.submap import Submap

    run_dir = Path(run_dir)
    facts = json.loads((run_dir / "run.json").read_text())
    names = list(facts.get("agents", {}))
    sp = run_dir / "summary.json"
    if sp.is_file():
        s = json.loads(sp.read_text())
        order = [s.get("reference")] + [n for n in s.get("merged", []) if n != s.get("reference")]
        order += [n for n in s.get("pending", {}) if n not in order]
        names = [n for n in order if n in names] + [n for n in names if n not in order]
    enc = _encoder(facts)
    out = []
    for n in names:
        d = run_dir / "agents" / n
        kp = d / "keyframes.txt"
        if not kp.is_file() or kp.stat().st_size == 0:
            continue
        tk, Tk = read_tum_trajectory(kp)
        kz = np.load(d / "keyframes.npz")
        if len(kz["t"]) != len(tk) or not np.allclose(kz["t"], tk, atol=1e-4):
            raise ValueError(f"{d}: keyframes.txt and keyframes.npz disagree")
        cam = facts["agents"][n]["camera"]
        K = np.asarray(cam["K"], dtype=np.float64)
        intr = CameraIntrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                                width=int(cam["width"]), height=int(cam["height"]))
        rgb = kz["rgb"]
        if "encodings" in kz.files and len(kz["encodings"]) == len(rgb):
            E = np.asarray(kz["encodings"], dtype=np.float32).copy()  # the live run's encodings
        else:  # run folders written before 2026-12-14: recompute with the encoder as it is now
            E = np.stack([np.asarray(enc.encode(im), dtype=np.float32).reshape(-1) for im in rgb])
        E /= np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-12)
        gt = None
        if with_gt:
            from cgsim.mission.rescore import _gt_at

            gt = _gt_at(run_dir, n, tk)
        out.append(Submap(agent=n, gaussians=GaussianMap.from_ply(d / "map.ply"),
                          keyframe_ids=kz["index"], timestamps=tk, T_submap_cam=Tk, images=rgb,
                          intrinsics=intr, encodings=E, T_world_cam_gt=gt))
    return out


def remerge_run(run_dir: str | Path, out_dir: str | Path, config=None, merge=None, submaps=None) -> Path:
    """Align and merge the run's submaps again into ``out_dir`` with ``config`` (AlignConfig).

    ``out_dir`` gets the merge outputs (global_map.ply, global/, pairs.json, summary.json) and
    links to the run's agents/, gt/ and run.json, so ``score_run(out_dir)`` scores it.
    ``submaps``: already loaded ones (load_run_submaps) to skip the loading.
    """
    from server.align_config import AlignConfig, MergeConfig
    from server.merge import GlobalMap

    run_dir, out = Path(run_dir).resolve(), Path(out_dir)
    if out.resolve() == run_dir:
        raise ValueError(f"remerge: out_dir must differ from the run folder {run_dir} (it would replace its agents/)")
    out.mkdir(parents=True, exist_ok=True)
    for name in ("agents", "gt", "run.json"):
        dst = out / name
        if dst.is_symlink() or dst.is_file():
            dst.unlink()
        elif dst.is_dir():
            shutil.rmtree(dst)
        os.symlink(run_dir / name, dst)
    gm = GlobalMap(config or AlignConfig(), merge or MergeConfig())
    for s in (submaps if submaps is not None else load_run_submaps(run_dir)):
        gm.add(s)
    gm.save(out)
    return out
