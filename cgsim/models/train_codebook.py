"""Regenerate the shipped VLAD artifact (``cgsim/models/data/vlad_codebook.npz``).

    python -m cgsim.models.train_codebook --out cgsim/models/data/vlad_codebook.npz [--cache DIR]

Stage 1 (codebook): renders of the training scenes at random free-space poses -> dense
RootSIFT -> local PCA -> k-means codebook -> VLAD of every training image (-> optional
PCA-whitening, off by default) and the mean colour-layout block.

Stage 2 (learned whitening, artifact version 3): on each scene of ``LW_SCENES``, three
agents on overlapping routes (the benchmark's protocol: profiles ``square``,
``ego-centric``, ``fast-straight``, 60 s, one keyframe per second, seed 0) are rendered with
depth; every cross-agent keyframe pair is labelled by ground-truth covisibility
(covisible >= 0.3, non-covisible < 0.05, the band between unused); the stage-1 encodings of
these keyframes fit a learned discriminative whitening (:func:`fit_learned_whitening`).
``--cache DIR`` keeps those renders + labels (``{scene}_s0.npz``: 160x120 rgb ``small``,
``pairs``, ``cov``) so that a rerun skips the ~2-3 min per scene.

Deterministic: the poses come from seeded generators, k-means is seeded k-means++ with a
fixed iteration count, and the eigen-decompositions are sign-fixed. The evaluation scene
``apartment`` and the design scenes ``apartment-4`` ... ``apartment-7`` are in neither
stage (benchmarks/place_recognition.py measures on them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["TRAIN_SCENES", "LW_SCENES", "LW_PROFILES", "sample_free_poses", "render_training_images",
           "render_covisibility_sequence", "fit_learned_whitening", "train_vlad", "add_learned_whitening",
           "main"]

TRAIN_SCENES: tuple[str, ...] = ("office", "hall", "apartment-1", "apartment-2", "apartment-3")
"""Scenes rendered for the codebook (the benchmark scene ``apartment`` is held out)."""

LW_SCENES: tuple[str, ...] = ("apartment-1", "apartment-2", "apartment-3", "apartment-8", "apartment-9",
                              "apartment-10", "apartment-11", "apartment-12")
"""Scenes whose covisibility-labelled sequences fit the learned whitening (``apartment`` and the
design scenes ``apartment-4`` ... ``-7`` are held out)."""

LW_PROFILES: tuple[str, ...] = ("square", "ego-centric", "fast-straight")
COVISIBLE, NON_COVISIBLE = 0.3, 0.05


def sample_free_poses(navmap, n: int, rng: np.random.Generator, height_jitter: float = 0.2,
                      pitch_deg: tuple[float, float] = (-25.0, 5.0), roll_deg: float = 5.0) -> np.ndarray:
    """``n`` random handheld camera poses T_world_cam [n, 4, 4] (OpenCV camera) over free cells.

    Position: a uniformly chosen free cell of ``navmap`` (jittered within it) at
    ``camera_height`` +- ``height_jitter`` m; yaw uniform; pitch uniform in ``pitch_deg``
    (negative = looking down); roll uniform in +- ``roll_deg``.
    """
    jj, ii = np.nonzero(navmap.free)
    if len(jj) == 0:
        raise ValueError("the navmap has no free cells")
    k = rng.integers(len(jj), size=n)
    xy = navmap.to_world(jj[k], ii[k]) + rng.uniform(-0.5, 0.5, (n, 2)) * navmap.resolution
    z = navmap.camera_height + rng.uniform(-height_jitter, height_jitter, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    pitch = np.deg2rad(rng.uniform(pitch_deg[0], pitch_deg[1], n))
    roll = np.deg2rad(rng.uniform(-roll_deg, roll_deg, n))
    out = np.zeros((n, 4, 4))
    for i in range(n):
        cy, sy, cp, sp = np.cos(yaw[i]), np.sin(yaw[i]), np.cos(pitch[i]), np.sin(pitch[i])
        fwd = np.array([cy * cp, sy * cp, sp])                 # pitch > 0 looks up
        right = np.array([sy, -cy, 0.0])
        down = np.cross(fwd, right)
        cr, sr = np.cos(roll[i]), np.sin(roll[i])
        x = cr * right + sr * down
        y = -sr * right + cr * down
        out[i, :3, :3] = np.stack([x, y, fwd], 1)
        out[i, :3, 3] = (xy[i, 0], xy[i, 1], z[i])
        out[i, 3, 3] = 1.0
    return out


def render_training_images(scenes=TRAIN_SCENES, per_scene: int = 120, width: int = 320, height: int = 240,
                           fovy_deg: float = 60.0, seed: int = 0, log=print) -> np.ndarray:
    """Render ``per_scene`` random free-space views of each scene -> rgb [S * per_scene, H, W, 3] uint8."""
    from cgsim.sim.renderer import SceneRenderer
    from cgsim.sim.scenes import load_scene
    from cgsim.types import CameraIntrinsics

    K = CameraIntrinsics.from_fov(width, height, fovy_deg)
    out = []
    for si, name in enumerate(scenes):
        t0 = time.perf_counter()
        scene = load_scene(name)
        poses = sample_free_poses(scene.navmap(), per_scene, np.random.default_rng([seed, si]))
        with SceneRenderer(scene.build_model(1, K), K, depth=False) as r:
            out.extend(r.render(0, T)[0] for T in poses)
        log(f"  rendered {per_scene} views of {name} in {time.perf_counter() - t0:.1f} s")
    return np.stack(out)


def render_covisibility_sequence(scene_name: str, profiles=LW_PROFILES, duration: float = 60.0,
                                 kf_dt: float = 1.0, seed: int = 0, width: int = 320, height: int = 240):
    """Agents on overlapping routes, rendered with depth, and the covisibility of their keyframes.

    The protocol of benchmarks/place_recognition.py: ``profiles`` planned together by
    ``cgsim.sim.profiles.plan_agents`` (rng seeded with ``seed``), a keyframe every ``kf_dt`` s
    over ``duration`` s, rendered at ``width`` x ``height``, fovy 60 deg. Returns rgb [N, H, W, 3]
    uint8, depth [N, H, W], T_world_cam [N, 4, 4], agent [N], K [3, 3], pairs [M, 2] (every
    pair i < j of different agents) and cov [M] (symmetric covisibility, mean of both
    directions, stride 4: :func:`cgsim.models.place_recognition.covisibility_symmetric`).
    """
    from cgsim.sim import profiles as prof
    from cgsim.sim.renderer import SceneRenderer
    from cgsim.sim.scenes import load_scene
    from cgsim.types import CameraIntrinsics

    from .place_recognition import covisibility_symmetric

    K = CameraIntrinsics.from_fov(width, height, 60.0)
    scene = load_scene(scene_name)
    trajs = prof.plan_agents(list(profiles), scene.navmap(), duration + 0.5, np.random.default_rng(seed))
    ts = np.arange(0.0, duration, kf_dt)
    rgb, depth, poses, agent = [], [], [], []
    with SceneRenderer(scene.build_model(1, K), K, depth=True) as r:
        for a, tr in enumerate(trajs):
            for T in tr.pose(tr.t_start + ts):
                c, d = r.render(0, T)
                rgb.append(c)
                depth.append(d)
                poses.append(T)
                agent.append(a)
    T = np.stack(poses)
    depth = np.stack(depth)
    agent = np.array(agent)
    n = len(T)
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if agent[i] != agent[j]],
                     dtype=np.int64).reshape(-1, 2)
    cov = np.array([covisibility_symmetric(T[i], depth[i], T[j], depth[j], K.K, stride=4) for i, j in pairs])
    return np.stack(rgb), depth, T, agent, K.K, pairs, cov


def _labelled_sequence(scene: str, cache: Path | None, seed: int = 0, log=print):
    """(rgb 160x120 [N, 120, 160, 3], pairs [M, 2], cov [M]) for one LW scene, cached in ``cache``."""
    import cv2

    f = cache / f"{scene}_s{seed}.npz" if cache is not None else None
    if f is not None and f.is_file():
        with np.load(f) as z:
            return z["small"], z["pairs"], z["cov"]
    t0 = time.perf_counter()
    rgb, _, _, _, _, pairs, cov = render_covisibility_sequence(scene, seed=seed)
    small = np.stack([cv2.resize(x, (160, 120), interpolation=cv2.INTER_AREA) for x in rgb])
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez(f, small=small, pairs=pairs, cov=cov)
    log(f"  rendered + labelled {scene}: {len(small)} keyframes, {int((cov >= COVISIBLE).sum())} covisible "
        f"pairs of {len(cov)} in {time.perf_counter() - t0:.0f} s")
    return small, pairs, cov


def fit_learned_whitening(X: list[np.ndarray], pairs: list[np.ndarray], cov: list[np.ndarray], *,
                          shrink: float = 1.0, dim: int = 0, pos: float = COVISIBLE,
                          neg: float = NON_COVISIBLE) -> tuple[np.ndarray, np.ndarray, dict]:
    """Learned discriminative whitening (Radenovic, Tolias & Chum, TPAMI 2018) from labelled pairs.

    X: per sequence, encodings [N_s, D]; pairs [M_s, 2] index rows of X[s]; cov [M_s] their
    ground-truth covisibility. Matching pairs (cov >= ``pos``) give C_S, the covariance of
    x_i - x_j, shrunk towards the identity: C_S + shrink * mean(diag C_S) * I; the whitening
    C_S^-1/2 is then rotated onto the principal axes (descending) of the whitened differences
    of non-matching pairs (cov < ``neg``). Returns (mean [D] (of all encodings), projection
    [P, D] (P = ``dim`` or D), info). ``shrink`` 1.0 was chosen on the design scenes
    apartment-4 ... -7 (0.1: less precision on them; 3 and 10: less too).
    """
    Xall = np.concatenate([np.asarray(x, np.float64) for x in X])
    mu = Xall.mean(0)
    dp, dn = [], []
    for x, p, c in zip(X, pairs, cov):
        x = np.asarray(x, np.float64)
        p, c = np.asarray(p), np.asarray(c)
        dp.append(x[p[c >= pos, 0]] - x[p[c >= pos, 1]])
        dn.append(x[p[c < neg, 0]] - x[p[c < neg, 1]])
    dp, dn = np.concatenate(dp), np.concatenate(dn)
    D = Xall.shape[1]
    if len(dp) < 10 or len(dn) < 10:
        raise ValueError(f"fit_learned_whitening: too few labelled pairs ({len(dp)} matching, {len(dn)} non-matching)")
    Cs = dp.T @ dp / len(dp)
    Cs += shrink * np.trace(Cs) / D * np.eye(D)
    w, V = np.linalg.eigh(Cs)
    Pw = (V / np.sqrt(w)) @ V.T                           # C_S^-1/2 (symmetric)
    y = dn @ Pw.T
    w2, V2 = np.linalg.eigh(y.T @ y / len(y))
    order = np.argsort(-w2, kind="stable")
    R = V2[:, order].T
    R *= np.sign(R[np.arange(D), np.argmax(np.abs(R), axis=1)])[:, None]     # sign-fixed rows
    P = (R @ Pw)[: (dim or D)]
    return mu, P, {"lw_matching_pairs": int(len(dp)), "lw_non_matching_pairs": int(len(dn)),
                   "lw_shrink": float(shrink), "lw_pos": float(pos), "lw_neg": float(neg)}


def _quantise_rows(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int8 rows with a per-row scale (rounding error < 0.4 % of each row's largest entry)."""
    scale = np.maximum(np.abs(P).max(axis=1), 1e-30) / 127.0
    return np.round(P / scale[:, None]).astype(np.int8), scale.astype(np.float32)


def add_learned_whitening(art: dict, scenes=LW_SCENES, cache: Path | None = None, shrink: float = 1.0,
                          seed: int = 0, log=print) -> dict:
    """Stage 2: fit the learned whitening of a stage-1 artifact on covisibility-labelled
    sequences of ``scenes`` -> the artifact with ``post_mean`` / ``post_proj`` / ``post_scale``."""
    import tempfile

    from .encoder_vlad import VladEncoder

    art = dict(art)
    art.update(post_mean=np.zeros(0, np.float32), post_proj=np.zeros((0, 0), np.int8), post_scale=np.zeros(0, np.float32))
    with tempfile.TemporaryDirectory() as td:
        p = Path(td) / "stage1.npz"
        s1 = {k: v for k, v in art.items() if not k.startswith("post_")}
        s1["version"] = np.int64(2)
        np.savez(p, **s1)
        enc = VladEncoder(p)
    X, P, C = [], [], []
    for sc in scenes:
        small, pairs, cov = _labelled_sequence(sc, cache, seed, log)
        X.append(np.stack([enc.pre_encode(im) for im in small]))
        P.append(pairs)
        C.append(cov)
    mu, proj, info = fit_learned_whitening(X, P, C, shrink=shrink)
    q, scale = _quantise_rows(proj)
    meta = json.loads(str(art["meta"]))
    meta.update(info, lw_scenes=list(scenes), lw_profiles=list(LW_PROFILES), lw_seed=int(seed))
    art.update(post_mean=mu.astype(np.float32), post_proj=q, post_scale=scale,
               meta=np.array(json.dumps(meta, sort_keys=True)))
    return art


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 25) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding -> centers [k, d] float32 (deterministic given rng)."""
    x = np.asarray(x, dtype=np.float32)
    n = len(x)
    xx = (x * x).sum(1)
    c = [x[int(rng.integers(n))]]
    d2 = np.maximum(xx - 2 * x @ c[0] + c[0] @ c[0], 0)
    for _ in range(1, k):
        i = int(rng.choice(n, p=d2 / d2.sum()))
        c.append(x[i])
        d2 = np.minimum(d2, np.maximum(xx - 2 * x @ x[i] + x[i] @ x[i], 0))
    c = np.stack(c)
    for _ in range(iters):
        a = np.argmin(xx[:, None] - 2 * x @ c.T + (c * c).sum(1)[None], axis=1)
        cnt = np.bincount(a, minlength=k)
        s = np.zeros_like(c)
        np.add.at(s, a, x)
        empty = cnt == 0
        c = np.where(empty[:, None], c, s / np.maximum(cnt, 1)[:, None])
        if empty.any():  # re-seed empty clusters on the farthest points
            far = np.argsort(-np.min(xx[:, None] - 2 * x @ c.T + (c * c).sum(1)[None], axis=1))
            c[np.nonzero(empty)[0]] = x[far[: int(empty.sum())]]
    return c.astype(np.float32)


def _pca(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean [d], eigenvalues [r] (descending), axes [r, d] (rows, sign-fixed) of samples x [n, d]."""
    x = np.asarray(x, dtype=np.float64)
    mu = x.mean(0)
    xc = x - mu
    if x.shape[0] < x.shape[1]:   # Gram trick: n << d for the VLAD vectors
        w, u = np.linalg.eigh(xc @ xc.T / len(x))
        w, u = w[::-1], u[:, ::-1]
        keep = w > 1e-12 * max(w[0], 1e-30)
        w, u = w[keep], u[:, keep]
        axes = (xc.T @ u / np.sqrt(w * len(x))).T
    else:
        w, v = np.linalg.eigh(xc.T @ xc / len(x))
        w, axes = w[::-1], v[:, ::-1].T
    sign = np.sign(axes[np.arange(len(axes)), np.argmax(np.abs(axes), axis=1)])
    return mu, np.maximum(w, 0), axes * sign[:, None]


def train_vlad(images: np.ndarray, *, work_size=(160, 120), step: int = 4, bin_sizes=(2, 4),
               contrast_min: float = 1.0, color_weight: float = 6.0, local_dim: int = 28, k: int = 32,
               dim: int = 0, whiten_reg: float = 1.0, hist_grid=(2, 2), hist_bins=(4, 4),
               hist_weight: float = 1.0, max_local: int = 60000, seed: int = 0,
               meta: dict | None = None) -> dict:
    """Fit the VLAD artifact on ``images`` [N, H, W, 3] uint8 -> dict of arrays (see ARTIFACT_KEYS).

    whiten_reg: eigenvalues are regularised as ``eig + whiten_reg * eig_max`` before
    whitening. Full whitening (0.1 or less) over-weights the low-variance directions that
    ~600 training images estimate badly: on the apartment benchmark precision at recall 0.6
    was 0.76 with 0.1, 0.79 with 1.0 (mild whitening), 0.81 for the unprojected 1024-dim VLAD.
    dim = 0 (default): no PCA, the VLAD block is the raw k * local_dim VLAD (on the held-out
    procedural apartments PCA-whitening to 128 or 512 dims lost 0.01-0.03 precision at recall
    0.6 against it). hist_*: the colour-layout block (encoder_vlad.color_layout).
    """
    import cv2

    from .encoder_vlad import ARTIFACT_VERSION, color_layout, local_descriptors, vlad_aggregate

    rng = np.random.default_rng(seed)
    W, H = work_size
    feats, hists = [], []
    for im in images:
        im = cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA) if im.shape[:2] != (H, W) else im
        feats.append(local_descriptors(im, step, bin_sizes, contrast_min, color_weight))
        hists.append(color_layout(im, hist_grid, hist_bins))
    hist_mean = np.mean(hists, axis=0).astype(np.float32)
    X = np.concatenate(feats)
    sub = X[rng.choice(len(X), min(len(X), max_local), replace=False)]
    lmean, _, laxes = _pca(sub)
    lproj = laxes[:local_dim].astype(np.float32)
    lmean = lmean.astype(np.float32)
    centers = _kmeans((sub - lmean) @ lproj.T, k, rng)
    V = np.stack([vlad_aggregate((f - lmean) @ lproj.T, centers) for f in feats])
    info = dict(meta or {})
    info.update(n_images=int(len(images)), n_local=int(len(X)), seed=int(seed))
    if dim > 0:
        vmean, eig, vaxes = _pca(V)
        if len(eig) < dim:
            raise ValueError(f"train_vlad: {len(images)} images give only {len(eig)} principal axes, dim={dim} needs more")
        proj = vaxes[:dim] / np.sqrt(eig[:dim] + whiten_reg * eig[0])[:, None]
        # int8 rows with a per-row scale keep the artifact under 200 KB (float16 would be 256 KiB
        # for 128 x 1024); the rounding error (< 0.4 % of each row's largest entry) does not move
        # the similarities by more than ~1e-3.
        scale = np.abs(proj).max(axis=1) / 127.0
        q = np.round(proj / scale[:, None]).astype(np.int8)
        info.update(explained_variance=float(eig[:dim].sum() / eig.sum()))
    else:
        vmean = np.zeros(V.shape[1])
        q, scale = np.zeros((0, V.shape[1]), np.int8), np.zeros(0)
    return {
        "version": np.int64(ARTIFACT_VERSION),
        "work_size": np.array(work_size, dtype=np.int64),
        "step": np.int64(step),
        "bin_sizes": np.array(bin_sizes, dtype=np.int64),
        "contrast_min": np.float64(contrast_min),
        "color_weight": np.float64(color_weight),
        "local_mean": lmean,
        "local_proj": lproj,
        "centers": centers.astype(np.float32),
        "pca_mean": vmean.astype(np.float32),
        "pca_proj": q,
        "pca_scale": scale.astype(np.float32),
        "hist_grid": np.array(hist_grid, dtype=np.int64),
        "hist_bins": np.array(hist_bins, dtype=np.int64),
        "hist_weight": np.float64(hist_weight),
        "hist_mean": hist_mean,
        "post_mean": np.zeros((dim or V.shape[1]) + hist_mean.shape[0], np.float32),
        "post_proj": np.zeros((0, (dim or V.shape[1]) + hist_mean.shape[0]), np.int8),   # stage 2 fills these
        "post_scale": np.zeros(0, np.float32),
        "meta": np.array(json.dumps(info, sort_keys=True)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cgsim.models.train_codebook", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "data" / "vlad_codebook.npz"))
    ap.add_argument("--scenes", nargs="+", default=list(TRAIN_SCENES))
    ap.add_argument("--per-scene", type=int, default=120, help="random views rendered per scene")
    ap.add_argument("--k", type=int, default=32, help="codebook size")
    ap.add_argument("--local-dim", type=int, default=28)
    ap.add_argument("--dim", type=int, default=0, help="VLAD size after PCA-whitening (0: no PCA, raw k * local-dim)")
    ap.add_argument("--hist-weight", type=float, default=1.0, help="weight of the colour-layout block")
    ap.add_argument("--color-weight", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lw-scenes", nargs="*", default=list(LW_SCENES),
                    help="scenes for the learned whitening (none: a version-3 artifact without it)")
    ap.add_argument("--lw-shrink", type=float, default=1.0)
    ap.add_argument("--cache", default=None, help="folder to keep / reuse the labelled LW sequences")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    print(f"rendering {a.per_scene} views x {len(a.scenes)} scenes at 320x240 ...")
    imgs = render_training_images(a.scenes, a.per_scene, seed=a.seed)
    art = train_vlad(imgs, k=a.k, local_dim=a.local_dim, dim=a.dim, color_weight=a.color_weight,
                     hist_weight=a.hist_weight, seed=a.seed,
                     meta={"scenes": a.scenes, "per_scene": a.per_scene, "render_size": [320, 240], "fovy_deg": 60.0})
    if a.lw_scenes:
        print(f"learned whitening on {len(a.lw_scenes)} labelled sequences ...")
        art = add_learned_whitening(art, a.lw_scenes, Path(a.cache) if a.cache else None, a.lw_shrink, a.seed)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **art)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB, vlad dim={a.dim or a.k * a.local_dim}, k={a.k}, "
          f"learned whitening {art['post_proj'].shape}) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
