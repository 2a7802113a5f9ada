"""Refinements of an initial T_S1_S2: pose-based (Adam on a twist) and render-based.

1. :func:`refine_pose_alignment` -- the paper's L(T) = sum_j ||T . P_j - Q_j||^2 over all
   neighbour poses: positions and orientations (Frobenius distance of rotations, weighted).
   P_j = client 2's submap poses T_S2_cam_j; Q_j = the same cameras as the view aligner sees
   them, brought into S1 by stage 1 of the Procrustes (T_S1_cam_j).
2. :func:`refine_render_alignment` -- a residual rigid correction, initialised at identity,
   optimised with Adam through the differentiable rasterizer so that submap 2 (moved by the
   current T_S1_S2) renders the same depth as submap 1 from common keyframe poses.

Both parameterise the correction as a twist about a pivot (the centroid of the data) rather
than about the S1 origin, so rotation and translation are decoupled for Adam; both decay the
learning rate geometrically to 1/20 and keep the best iterate seen, so they never return a
transform worse (on their objective) than the one they were given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cgsim.geometry import se3_exp, se3_from_rt, se3_inverse


@dataclass(frozen=True, slots=True)
class RefineResult:
    """T_S1_S2 [4, 4] refined; loss before/after; iterations run; pixels used (render only)."""

    T_S1_S2: np.ndarray
    loss_init: float
    loss_final: float
    iters: int
    n_pixels: int = -1


def _pivot(c: np.ndarray) -> np.ndarray:
    return se3_from_rt(np.eye(3), np.asarray(c, dtype=np.float64))


def _schedule(opt, iters: int):
    return torch.optim.lr_scheduler.ExponentialLR(opt, gamma=(1.0 / 20.0) ** (1.0 / max(iters, 1)))


def pose_alignment_loss(T: np.ndarray, P: np.ndarray, Q: np.ndarray, rot_weight: float = 1.0) -> float:
    """mean_j ||t(T P_j) - t(Q_j)||^2 + w ||R(T P_j) - R(Q_j)||_F^2 (m^2)."""
    TP = np.asarray(T)[None] @ np.asarray(P)
    lt = ((TP[:, :3, 3] - Q[:, :3, 3]) ** 2).sum(-1).mean()
    lr_ = ((TP[:, :3, :3] - Q[:, :3, :3]) ** 2).sum((-1, -2)).mean()
    return float(lt + rot_weight * lr_)


def pose_alignment_grad(T: np.ndarray, P: np.ndarray, Q: np.ndarray, rot_weight: float = 1.0) -> np.ndarray:
    """Gradient [6] (rho, phi) of :func:`pose_alignment_loss` at exp(delta) T, delta = 0."""
    TP = np.asarray(T)[None] @ np.asarray(P)
    p, q = TP[:, :3, 3], Q[:, :3, 3]
    g_rho = 2.0 * (p - q).mean(0)
    # d/dphi ||p + phi x p - q||^2 = 2 phi . (p x (p - q))
    g_phi = 2.0 * np.cross(p, p - q).mean(0)
    # d/dphi ||exp(phi^) R - Rq||_F^2 = 2 <phi^, (R - Rq) R^T>
    M = (TP[:, :3, :3] - Q[:, :3, :3]) @ np.swapaxes(TP[:, :3, :3], 1, 2)
    g_phi += rot_weight * 2.0 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0],
                                          M[:, 1, 0] - M[:, 0, 1]], -1).mean(0)
    return np.r_[g_rho, g_phi]


def refine_pose_alignment(T_init: np.ndarray, P: np.ndarray, Q: np.ndarray, iters: int = 300,
                          lr_trans: float = 0.01, lr_rot: float = 0.01, rot_weight: float = 1.0
                          ) -> RefineResult:
    """Minimise :func:`pose_alignment_loss` over rigid T with Adam on a twist.

    T_init [4, 4] (S2 -> S1); P [n, 4, 4] poses in S2; Q [n, 4, 4] target poses in S1 (rigid).
    Each iteration takes the analytic gradient w.r.t. a twist delta at 0 of
    ``C exp(delta) C^-1 T`` (C: pivot at the targets' centroid), lets Adam (beta 0.9/0.999,
    lr 0.01 / 0.01 as in the paper) turn it into a step, and folds the step into T -- the
    MonoGS-style "optimise a delta twist, then update the pose" loop, done in numpy because
    300 tiny torch autograd iterations cost seconds on a loaded 2-core CPU.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) == 0:
        raise ValueError(f"refine_pose_alignment: P and Q must be matching [n, 4, 4], got {P.shape}, {Q.shape}")
    C = _pivot(Q[:, :3, 3].mean(0))
    Ci = se3_inverse(C)
    Pp, Qp = Ci @ np.asarray(T_init, dtype=np.float64) @ P, Ci @ Q
    lr = np.r_[np.full(3, lr_trans), np.full(3, lr_rot)]
    gamma = (1.0 / 20.0) ** (1.0 / max(iters, 1))
    b1, b2, eps = 0.9, 0.999, 1e-12
    m, v = np.zeros(6), np.zeros(6)
    D = np.eye(4)  # the correction about the pivot
    loss0 = pose_alignment_loss(D, Pp, Qp, rot_weight)
    best = (loss0, D)
    for k in range(1, iters + 1):
        g = pose_alignment_grad(D, Pp, Qp, rot_weight)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        step = -lr * gamma ** (k - 1) * (m / (1 - b1 ** k)) / (np.sqrt(v / (1 - b2 ** k)) + eps)
        D = se3_exp(step) @ D
        val = pose_alignment_loss(D, Pp, Qp, rot_weight)
        if val < best[0]:
            best = (val, D)
    T = C @ best[1] @ Ci @ T_init
    return RefineResult(T, loss0, best[0], iters)


def _adjoint_torch(A: np.ndarray) -> torch.Tensor:
    """Adjoint [6, 6] of a rigid A for twists (rho, phi): exp(Ad_A xi) = A exp(xi) A^-1."""
    R, t = A[:3, :3], A[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ad = np.zeros((6, 6))
    Ad[:3, :3], Ad[:3, 3:], Ad[3:, 3:] = R, tx @ R, R
    return torch.as_tensor(Ad)


def refine_render_alignment(T_S1_S2: np.ndarray, gauss1, gauss2, T_S1_views: np.ndarray, intrinsics,
                            iters: int = 30, lr: float = 0.003, scale: float = 0.5,
                            opacity: float = 0.5, max_depth_diff: float = 0.5,
                            backend: str = "auto") -> RefineResult:
    """Residual rigid correction D (about the views' centroid) so that submap 2 moved by
    ``D @ T_S1_S2`` renders submap 1's depth from the common poses.

    gauss1, gauss2: GaussianMaps in S1 and S2; T_S1_views [V, 4, 4] common camera poses in S1;
    intrinsics: the camera (CameraIntrinsics) rendered at ``scale``. Loss: mean L1 of depth over
    pixels where both opacities exceed ``opacity`` and the depths differ by less than
    ``max_depth_diff`` metres (occlusion edges out).
    """
    from cgsim.splat.rasterize import render

    views = np.asarray(T_S1_views, dtype=np.float64).reshape(-1, 4, 4)
    intr = intrinsics.scaled(scale) if scale != 1.0 else intrinsics
    K, W, H = intr.K, intr.width, intr.height
    g1, g2 = gauss1.detach(), gauss2.detach()
    C = _pivot(views[:, :3, 3].mean(0))
    targets, g2s, Ads, T_wc2 = [], [], [], []
    with torch.no_grad():
        for Tv in views:
            o1 = render(g1, Tv, K, W, H, backend=backend)
            Tv2 = se3_inverse(T_S1_S2) @ Tv  # the common view in S2 coordinates
            o2 = render(g2, Tv2, K, W, H, backend=backend)
            vis = o2.visible.cpu().numpy()
            targets.append((o1.depth, o1.opacity))
            g2s.append(g2.select(torch.as_tensor(np.nonzero(vis)[0])) if vis.any() else g2)
            # T_cam_S2' = T_cam_S1 C exp(xi) C^-1 T_S1_S2 = exp(Ad_A xi) T_cam_S2 with A = T_cam_S1 C
            Ads.append(_adjoint_torch(se3_inverse(Tv) @ C).float())
            T_wc2.append(Tv2)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([xi], lr=lr)
    sched = _schedule(opt, iters)
    best = (float("inf"), np.zeros(6), 0)
    loss0 = None
    for _ in range(iters + 1):
        opt.zero_grad()
        total, npx = 0.0, 0
        losses = []
        for (d1, a1), gv, Ad, Tv2 in zip(targets, g2s, Ads, T_wc2):
            delta = Ad @ xi.float()
            o = render(gv, Tv2, K, W, H, backend=backend, pose_delta=delta, pose_only=True)
            with torch.no_grad():
                mask = (a1 > opacity) & (o.opacity > opacity) & ((o.depth - d1).abs() < max_depth_diff)
            n = int(mask.sum())
            if n:
                losses.append(((o.depth - d1).abs() * mask).sum() / n)
                npx += n
        if not losses:
            break
        loss = torch.stack(losses).mean()
        val = float(loss.detach())
        loss0 = val if loss0 is None else loss0
        if val < best[0]:
            best = (val, xi.detach().numpy().copy(), npx)
        if _ == iters:
            break
        loss.backward()
        opt.step()
        sched.step()
    if loss0 is None:
        return RefineResult(np.asarray(T_S1_S2, dtype=np.float64), float("nan"), float("nan"), 0, 0)
    T = C @ se3_exp(best[1]) @ se3_inverse(C) @ T_S1_S2
    return RefineResult(T, loss0, best[0], iters, best[2])


# ----------------------------------------------------------------------------- direct (2D-3D)

@dataclass(frozen=True, slots=True)
class DirectResult:
    """T_S1_S2 [4, 4]; reprojection inliers / observations used; RMS of the inliers (px);
    which hypothesis seeded the refinement."""

    T_S1_S2: np.ndarray
    n_inliers: int
    n_obs: int
    rms_px: float
    seed: str


def _project(X: np.ndarray, T_cam_frame: np.ndarray, intr) -> tuple[np.ndarray, np.ndarray]:
    Xc = X @ T_cam_frame[:3, :3].T + T_cam_frame[:3, 3]
    z = Xc[:, 2]
    ok = z > 0.05
    zz = np.where(ok, z, 1.0)
    return np.c_[Xc[:, 0] / zz * intr.fx + intr.cx, Xc[:, 1] / zz * intr.fy + intr.cy], ok


class _Obs:
    """Pooled two-way observations of verified keyframe pairs.

    Direction "b": 3D point of submap 1 (X_a) seen at pixel uv_b in keyframe j of submap 2;
    direction "a": 3D point of submap 2 (X_b) seen at uv_a in keyframe i of submap 1.
    """

    def __init__(self, s1, s2, cands):
        X1, uvb, Tcb, X2, uva, Tca, C1, C2 = [], [], [], [], [], [], [], []
        for c in cands:
            if c.uv_a is None:
                continue
            ok = np.isfinite(c.X_a).all(1)
            X1.append(c.X_a[ok]); uvb.append(c.uv_b[ok])
            Tcb.append(np.repeat(se3_inverse(s2.T_submap_cam[c.j])[None], ok.sum(), 0))
            C1.append(np.repeat(s1.T_submap_cam[c.i][None, :3, 3], ok.sum(), 0))  # X_a lifted from camera i
            ok = np.isfinite(c.X_b).all(1)
            X2.append(c.X_b[ok]); uva.append(c.uv_a[ok])
            Tca.append(np.repeat(se3_inverse(s1.T_submap_cam[c.i])[None], ok.sum(), 0))
            C2.append(np.repeat(s2.T_submap_cam[c.j][None, :3, 3], ok.sum(), 0))
        cat = lambda L, d: np.concatenate(L) if L else np.zeros((0,) + d)
        self.X1, self.uvb, self.Tcb = cat(X1, (3,)), cat(uvb, (2,)), cat(Tcb, (4, 4))
        self.X2, self.uva, self.Tca = cat(X2, (3,)), cat(uva, (2,)), cat(Tca, (4, 4))
        self.C1, self.C2 = cat(C1, (3,)), cat(C2, (3,))
        self.i1, self.i2 = s1.intrinsics, s2.intrinsics

    def with_depth_scales(self, k1: float, k2: float) -> "_Obs":
        """A copy whose lifted points lie ``k1`` / ``k2`` times as far from the cameras they
        were lifted from (submap 1's / submap 2's): a depth-scale error of either side."""
        o = object.__new__(_Obs)
        o.__dict__.update(self.__dict__)
        o.X1 = self.C1 + k1 * (self.X1 - self.C1)
        o.X2 = self.C2 + k2 * (self.X2 - self.C2)
        return o

    def __len__(self):
        return len(self.X1) + len(self.X2)

    def residuals(self, T: np.ndarray) -> np.ndarray:
        """Pixel residuals [N, 2] (direction b first, then a); 1e3 px behind a camera."""
        Ti = se3_inverse(T)
        out = []
        for X, uv, Tc, M, intr in ((self.X1, self.uvb, self.Tcb, Ti, self.i2),
                                   (self.X2, self.uva, self.Tca, T, self.i1)):
            if not len(X):
                continue
            Xf = X @ M[:3, :3].T + M[:3, 3]  # into the other submap's frame
            Xc = np.einsum("nij,nj->ni", Tc[:, :3, :3], Xf) + Tc[:, :3, 3]
            z = Xc[:, 2]
            ok = z > 0.05
            zz = np.where(ok, z, 1.0)
            r = np.c_[Xc[:, 0] / zz * intr.fx + intr.cx, Xc[:, 1] / zz * intr.fy + intr.cy] - uv
            r[~ok] = 1e3
            out.append(r)
        return np.concatenate(out) if out else np.zeros((0, 2))


def reprojection_inliers(s1, s2, cands, T: np.ndarray, px: float = 3.0) -> int:
    """Pooled two-way reprojection inliers (< ``px``) of T_S1_S2 over the verified pairs."""
    obs = _Obs(s1, s2, cands)
    return int((np.linalg.norm(obs.residuals(T), axis=1) < px).sum()) if len(obs) else 0


def direct_alignment(s1, s2, cands, px: float = 2.0, hypotheses: list[tuple[str, np.ndarray]] | None = None,
                     max_nfev: int = 50) -> DirectResult | None:
    """T_S1_S2 from verified keyframe pairs alone, metric, no view aligner.

    Hypotheses: each pair's 3D-3D rigid consensus (``CandidatePair.T_a_b``), each pair's PnP of
    keyframe j against submap 1's lifted points and of keyframe i against submap 2's (pycolmap
    LO-RANSAC), plus any given ones. The hypothesis with the most pooled two-way reprojection
    inliers (< 3 px) seeds a robust (Cauchy, ``px``) Gauss-Newton refinement of all pooled
    reprojection residuals of both directions. Bearings are accurate to a fraction of a pixel
    while monocular depth carries a few per cent of (per-frame) scale error, so the reprojection
    objective fixes the rotation far better than a 3D-3D fit over a small overlap does.
    """
    from scipy.optimize import least_squares

    from .view_alignment import _pnp

    obs = _Obs(s1, s2, cands)
    if len(obs) < 6:
        return None
    hyps = list(hypotheses or [])
    for c in cands:
        if c.T_a_b is not None:
            hyps.append((f"rigid3d({c.i},{c.j})", c.T_a_b))
        if c.uv_a is None:
            continue
        ok = np.isfinite(c.X_a).all(1)
        if ok.sum() >= 6:
            r = _pnp(c.uv_b[ok], c.X_a[ok], s2.intrinsics, 3.0)  # T_cb_S1
            if r is not None:
                hyps.append((f"pnp_b({c.i},{c.j})", se3_inverse(r[0]) @ se3_inverse(s2.T_submap_cam[c.j])))
        ok = np.isfinite(c.X_b).all(1)
        if ok.sum() >= 6:
            r = _pnp(c.uv_a[ok], c.X_b[ok], s1.intrinsics, 3.0)  # T_ca_S2
            if r is not None:
                hyps.append((f"pnp_a({c.i},{c.j})", s1.T_submap_cam[c.i] @ r[0]))
    if not hyps:
        return None

    def n_inl(T):
        return int((np.linalg.norm(obs.residuals(T), axis=1) < 3.0).sum())

    scores = [n_inl(T) for _, T in hyps]
    k = int(np.argmax(scores))
    name, T0 = hyps[k]

    def fun(xi):
        return obs.residuals(T0 @ se3_exp(xi)).ravel()

    sol = least_squares(fun, np.zeros(6), loss="cauchy", f_scale=px, max_nfev=max_nfev, x_scale=0.01)
    T = T0 @ se3_exp(sol.x)
    r = np.linalg.norm(obs.residuals(T), axis=1)
    inl = r < 3.0
    if inl.sum() < scores[k]:  # never worse than the seed on its own criterion
        T, r = T0, np.linalg.norm(obs.residuals(T0), axis=1)
        inl = r < 3.0
    rms = float(np.sqrt((r[inl] ** 2).mean())) if inl.any() else float("nan")
    return DirectResult(T, int(inl.sum()), len(r), rms, name)


def depth_scale_sensitivity(s1, s2, cands, T: np.ndarray, rel: float = 0.05, px: float = 2.0,
                            at: np.ndarray | None = None, max_nfev: int = 30) -> float:
    """Metres the direct estimate ``T`` (T_S1_S2) moves when the two submaps' depths are off by
    ``rel`` in opposite directions: the pooled reprojection problem is re-solved from ``T`` with submap 1's lifted
    points pushed ``1 + rel`` times as far from their cameras and submap 2's ``1 - rel`` times,
    and the other way round; the larger displacement of the point ``at`` (submap-2 frame; its
    origin when None) is returned.

    Why: bearings fix the rotation, but the translation comes from the lifted depths. A
    monocular metric-depth model is off by a few per cent per frame (``SimulatedDepthParams``:
    5 % scale), and two agents' estimates of one surface disagree by that much. Where the
    shared surfaces are near, that moves the estimate by centimetres; where the only overlap is
    a far wall seen from metres apart (the hall missions with one agent on a straight line) it
    moves it by metres, while the reprojection residuals stay at a pixel. The estimate is then
    undetermined, and a merge on it would be wrong by as much (docs/alignment.md)."""
    from scipy.optimize import least_squares

    obs = _Obs(s1, s2, cands)
    if len(obs) < 6:
        return float("inf")
    p = np.zeros(3) if at is None else np.asarray(at, dtype=np.float64)
    worst = 0.0
    for k1, k2 in ((1.0 + rel, 1.0 - rel), (1.0 - rel, 1.0 + rel)):
        o = obs.with_depth_scales(k1, k2)
        sol = least_squares(lambda xi: o.residuals(T @ se3_exp(xi)).ravel(), np.zeros(6), loss="cauchy",
                            f_scale=px, max_nfev=max_nfev, x_scale=0.01)
        Tk = T @ se3_exp(sol.x)
        moved = float(np.linalg.norm((Tk[:3, :3] @ p + Tk[:3, 3]) - (T[:3, :3] @ p + T[:3, 3])))
        worst = max(worst, moved if np.isfinite(moved) else float("inf"))  # NaN is not "determined"
    return worst


def rotation_std(s1, s2, cands, T: np.ndarray, px: float = 1.0, at: np.ndarray | None = None,
                 inlier_px: float = 3.0) -> tuple[float, float]:
    """Standard errors of the direct estimate ``T`` (T_S1_S2) that keypoint errors of ``px``
    pixels would give it: (rotation, degrees, about its worst axis; displacement of the point
    ``at`` of submap 2, metres, along its worst direction). (inf, inf) when undetermined.

    Linearised (Gauss-Newton) covariance ``px^2 (J^T J)^-1`` of the pooled two-way reprojection
    problem of :func:`direct_alignment` at ``T``, over its inlier observations (< ``inlier_px``),
    translation free: a property of the matched geometry and of the focal length in pixels, not
    of the particular noise. Why: where the overlap is a narrow, near-planar patch (a wall seen
    at the edges of two views whose axes are 50-70 deg apart) at 80x60 px (1 px = 1.1 deg), a
    rotation about the seen surface, with the translation that keeps the surface in place,
    moves the pixels by a fraction of a pixel: a few matches with a wrong lifted depth (on a
    depth edge) or a pixel of noise then move the estimate by tens of degrees along that valley
    while every residual stays at a pixel, the inlier count at 20+ and the depth-scale
    sensitivity at centimetres (docs/alignment.md, step 1d). Observations are counted as they
    enter the fit (each match twice, once per direction; a keypoint shared by pooled pairs once
    per pair), so the standard error is on the optimistic side; the limit is set with that."""
    obs = _Obs(s1, s2, cands)
    if len(obs) < 6:
        return float("inf"), float("inf")
    inl = np.linalg.norm(obs.residuals(T), axis=1) < inlier_px
    if inl.sum() < 3:
        return float("inf"), float("inf")

    def f(xi):
        return obs.residuals(T @ se3_exp(xi))[inl].ravel()

    h = 1e-6
    J = np.stack([(f(e) - f(-e)) / (2 * h) for e in np.eye(6) * h], axis=1)
    H = J.T @ J
    w = np.linalg.eigvalsh(H)
    if not np.all(np.isfinite(w)) or w.min() <= 1e-12 * max(w.max(), 1e-300):
        return float("inf"), float("inf")
    C = np.linalg.inv(H) * px ** 2
    rot = float(np.rad2deg(np.sqrt(max(np.linalg.eigvalsh(C[3:, 3:]).max(), 0.0))))
    p = np.zeros(3) if at is None else np.asarray(at, dtype=np.float64)
    R = T[:3, :3]  # d(T exp(xi) p)/dxi at 0 = R [I | -[p]x]
    D = np.stack([R @ (e[:3] + np.cross(e[3:], p)) for e in np.eye(6)], axis=1)
    trans = float(np.sqrt(max(np.linalg.eigvalsh(D @ C @ D.T).max(), 0.0)))
    return rot, trans
