"""Server-side pose-graph optimisation over every merged submap's keyframes (SE(3)).

The paper aligns each new submap with one rigid T_S1_S2 from one matched keyframe pair and
stops there; an agent's own drift between its start and the meeting place then stays in the
global map. Here, once submaps are merged, all their keyframes become nodes of one graph in
the reference frame:

- **odometry edges**: consecutive keyframes (by timestamp) of one submap, measured relative
  pose = the agent's own ``T_ci^-1 T_cj``; uncertainty grows with the step
  (``odom_sigma_t_m + odom_sigma_t_rel * |step|``, ``odom_sigma_r_deg + odom_sigma_r_per_m * |step|``);
- **inter-agent edges**: every geometrically verified keyframe pair across two merged submaps,
  measured relative pose from that pair alone (two-way reprojection fit, refine.direct_alignment);
- **loop edges**: an agent's own revisits (encoding similarity between keyframes at least
  ``loop_min_gap_s`` apart + the same geometric verification), measured the same way.

Residual of an edge (i -> j, measurement Z): ``E = Z^-1 T_i^-1 T_j``,
``r = [t(E) / sigma_t, log(R(E)) / sigma_r]``; nodes parameterised by a right perturbation
``T_i = T_i exp(x_i)`` (rotation and translation retracted separately), re-linearised every
iteration; the first keyframe of the reference submap is held by a stiff prior (the gauge).
Solved by Levenberg-Marquardt with analytic Jacobians and scipy's sparse solver; match edges
that disagree with the initial (rigidly merged) poses by more than 2 m / 30 deg are rejected first (look-alike rooms give 90-180 deg), the rest go through a
Cauchy loss with ``f_scale`` = ``robust_scale`` sigmas, so a wrong edge that survived
verification is down-weighted instead of bending the map. Used by server.merge.GlobalMap when
``AlignConfig.pose_graph`` is on (off by default: docs/alignment.md, "Measured").

    poses = {"a": Ta [Ka, 4, 4], "b": Tb [Kb, 4, 4]}    # initial T_ref_kf (rigid merge)
    edges = odometry_edges("a", Ta_sub, ta) + odometry_edges("b", Tb_sub, tb) + [Edge(...)]
    res = optimise_pose_graph(poses, edges, gauge=("a", 0))
    res.poses["b"]                                      # corrected T_ref_kf

:func:`deform_gaussians` then moves each Gaussian rigidly with its anchor keyframe's correction
``T_new_k T_old_k^-1`` (anchor = the keyframe whose viewing point ``c_k + anchor_depth_m * z_k``
is nearest to the Gaussian's centre).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cgsim.geometry import se3_inverse, so3_exp, so3_log

__all__ = ["Edge", "PoseGraphResult", "odometry_edges", "optimise_pose_graph", "anchor_keyframes",
           "deform_gaussians", "relative_pose"]


@dataclass(frozen=True, slots=True)
class Edge:
    """A relative-pose measurement between keyframe ``i`` of submap ``a`` and ``j`` of ``b``.

    Z [4, 4] = measured T_ci_cj (camera j -> camera i); sigma_t (m), sigma_r (rad): standard
    deviations of its translation and rotation; kind: "odom", "inter" or "loop"."""

    kind: str
    a: str
    i: int
    b: str
    j: int
    Z: np.ndarray = field(repr=False)
    sigma_t: float
    sigma_r: float
    info: dict = field(default_factory=dict, compare=False, repr=False)


@dataclass
class PoseGraphResult:
    """Corrected poses per submap (T_ref_kf [K, 4, 4]); whitened cost 0.5 sum r^2 before / after
    (robust loss applied); function evaluations; per-edge whitened residual norm after
    (same order as the edges given); seconds."""

    poses: dict
    cost_init: float
    cost_final: float
    nfev: int
    residual_norms: np.ndarray
    seconds: float
    n_edges: dict


def relative_pose(Ti: np.ndarray, Tj: np.ndarray) -> np.ndarray:
    return se3_inverse(Ti) @ Tj


def odometry_edges(agent: str, T_sub_kf: np.ndarray, timestamps: np.ndarray, sigma_t: float = 0.01,
                   sigma_t_rel: float = 0.05, sigma_r_deg: float = 0.3, sigma_r_per_m: float = 1.0) -> list[Edge]:
    """Edges between consecutive keyframes (by time) of one submap, from its own poses."""
    order = np.argsort(np.asarray(timestamps), kind="stable")
    T = np.asarray(T_sub_kf, dtype=np.float64)
    out = []
    for i, j in zip(order[:-1], order[1:]):
        Z = relative_pose(T[i], T[j])
        d = float(np.linalg.norm(Z[:3, 3]))
        out.append(Edge("odom", agent, int(i), agent, int(j), Z, sigma_t + sigma_t_rel * d,
                        np.deg2rad(sigma_r_deg + sigma_r_per_m * d)))
    return out


def gate_edges(poses: dict, edges: list[Edge], gate_t_m: float = 2.0, gate_r_deg: float = 30.0
               ) -> tuple[list[Edge], list[Edge]]:
    """(kept, rejected): match edges (not odometry) that disagree with the initial poses by more
    than ``gate_t_m`` / ``gate_r_deg`` are rejected. The initial poses carry the agents' drift
    (a few degrees, tens of cm), not a look-alike's 90-180 degrees."""
    kept, rej = [], []
    for e in edges:
        if e.kind != "odom" and e.a in poses and e.b in poses:
            D = se3_inverse(e.Z) @ relative_pose(poses[e.a][e.i], poses[e.b][e.j])
            if (np.linalg.norm(D[:3, 3]) > gate_t_m
                    or np.rad2deg(np.linalg.norm(so3_log(D[:3, :3]))) > gate_r_deg):
                rej.append(e)
                continue
        kept.append(e)
    return kept, rej


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def optimise_pose_graph(poses: dict, edges: list[Edge], gauge: tuple[str, int], robust_scale: float = 3.0,
                        max_iters: int = 30, gauge_sigma: float = 1e-4, gate_t_m: float = 2.0,
                        gate_r_deg: float = 30.0, gnc_start: float = 50.0) -> PoseGraphResult:
    """Minimise the robust whitened edge residuals over all keyframe poses (module docstring).

    poses: {submap name: initial T_ref_kf [K, 4, 4]}; edges between their keyframes;
    gauge: (name, index) of the node held in place (stiff prior). Match edges are first gated
    against the initial poses (:func:`gate_edges`). Then Levenberg-Marquardt on right
    perturbations, re-linearised every iteration with analytic Jacobians, the Cauchy loss as
    iteratively re-weighted least squares (per-edge weight 1 / (1 + |r_e|^2 / c^2)) and a
    graduated scale c from ``gnc_start`` down to ``robust_scale`` sigmas (halved per
    iteration), so that the first steps see all edges and wrong ones lose weight as the graph
    settles. The scipy sparse solver does the 6N x 6N normal equations.
    ``residual_norms`` covers the edges kept, in order."""
    from scipy.sparse import csr_matrix, identity
    from scipy.sparse.linalg import spsolve

    from cgsim.geometry import so3_left_jacobian_inv

    t_start = time.perf_counter()
    names = list(poses)
    base, off = {}, 0
    for n in names:
        base[n] = off
        off += len(poses[n])
    N = off
    T = np.concatenate([np.asarray(poses[n], dtype=np.float64) for n in names]) if names else np.zeros((0, 4, 4))
    edges = [e for e in edges if e.a in base and e.b in base]
    edges, rejected = gate_edges(poses, edges, gate_t_m, gate_r_deg)
    counts = {k: sum(e.kind == k for e in edges) for k in ("odom", "inter", "loop")}
    counts["rejected"] = len(rejected)
    if not edges or N < 2:
        return PoseGraphResult({n: np.asarray(poses[n]).copy() for n in names}, 0.0, 0.0, 0,
                               np.zeros(len(edges)), time.perf_counter() - t_start, counts)
    ei = np.array([base[e.a] + e.i for e in edges])
    ej = np.array([base[e.b] + e.j for e in edges])
    Zinv = np.stack([se3_inverse(e.Z) for e in edges])
    RzT = Zinv[:, :3, :3]
    W6 = np.c_[np.repeat([[1.0 / e.sigma_t] for e in edges], 3, 1), np.repeat([[1.0 / e.sigma_r] for e in edges], 3, 1)]
    g = base[gauge[0]] + int(gauge[1])
    T_g = T[g].copy()
    E = len(edges)
    zero = np.zeros(6)

    def residuals(Tn):
        Ri, Rj, ti, tj = Tn[ei, :3, :3], Tn[ej, :3, :3], Tn[ei, :3, 3], Tn[ej, :3, 3]
        Rrel = np.swapaxes(Ri, 1, 2) @ Rj
        trel = np.einsum("nji,nj->ni", Ri, tj - ti)
        tE = np.einsum("nij,nj->ni", RzT, trel) + Zinv[:, :3, 3]
        rr = so3_log(RzT @ Rrel)
        return np.c_[tE, rr] * W6, Rrel, trel, rr

    def cost(r, c):
        return float(0.5 * c * c * np.log1p((r ** 2).sum(1) / (c * c)).sum())

    def retract(Tn, dx):
        out = Tn.copy()
        out[:, :3, :3] = Tn[:, :3, :3] @ so3_exp(dx[:, 3:])
        out[:, :3, 3] = Tn[:, :3, 3] + np.einsum("nij,nj->ni", Tn[:, :3, :3], dx[:, :3])
        return out

    r0 = residuals(T)[0]
    c_final = float(robust_scale)
    cost_init = cost(r0, c_final)
    lam, c, it = 1e-4, max(float(gnc_start), c_final), 0
    rows = (6 * np.arange(E)[:, None] + np.arange(6)[None])  # [E, 6]
    for it in range(1, max_iters + 1):
        r, Rrel, trel, rr = residuals(T)
        w = 1.0 / (1.0 + (r ** 2).sum(1) / (c * c))  # IRLS weights of the Cauchy loss
        Jri = so3_left_jacobian_inv(-rr)  # inverse right Jacobian of the rotation residual
        Z3 = np.zeros((E, 3, 3))
        # d r / d (rho_i, phi_i) and d r / d (rho_j, phi_j), unwhitened [E, 6, 6]
        Ji = np.concatenate([np.concatenate([-RzT, RzT @ _skew(trel)], 2),
                             np.concatenate([Z3, -Jri @ np.swapaxes(Rrel, 1, 2)], 2)], 1)
        Jj = np.concatenate([np.concatenate([RzT @ Rrel, Z3], 2), np.concatenate([Z3, Jri], 2)], 1)
        sw = np.sqrt(w)[:, None, None] * W6[:, :, None]
        Ji, Jj = Ji * sw, Jj * sw
        rw = r * np.sqrt(w)[:, None]
        cols_i = 6 * ei[:, None] + np.arange(6)[None]
        cols_j = 6 * ej[:, None] + np.arange(6)[None]
        R_ = np.broadcast_to(rows[:, :, None], (E, 6, 6))
        J = csr_matrix((np.r_[Ji.ravel(), Jj.ravel(), np.full(6, 1.0 / gauge_sigma)],
                        (np.r_[R_.ravel(), R_.ravel(), 6 * E + np.arange(6)],
                         np.r_[np.broadcast_to(cols_i[:, None, :], (E, 6, 6)).ravel(),
                               np.broadcast_to(cols_j[:, None, :], (E, 6, 6)).ravel(), 6 * g + np.arange(6)])),
                       shape=(6 * E + 6, 6 * N))
        dg = se3_inverse(T_g) @ T[g]
        rg = np.r_[T_g[:3, :3].T @ (T[g, :3, 3] - T_g[:3, 3]), so3_log(dg[:3, :3])] / gauge_sigma
        rvec = np.r_[rw.ravel(), rg]
        H = (J.T @ J).tocsc()
        b = J.T @ rvec
        cur = cost(r, c) + 0.5 * float(rg @ rg)
        improved = False
        for _ in range(8):
            dx = -spsolve(H + lam * identity(6 * N, format="csc"), b).reshape(N, 6)
            Tn = retract(T, dx)
            rn = residuals(Tn)[0]
            dgn = se3_inverse(T_g) @ Tn[g]
            rgn = np.r_[T_g[:3, :3].T @ (Tn[g, :3, 3] - T_g[:3, 3]), so3_log(dgn[:3, :3])] / gauge_sigma
            if cost(rn, c) + 0.5 * float(rgn @ rgn) <= cur:
                T, lam, improved = Tn, max(lam / 3.0, 1e-9), True
                break
            lam *= 10.0
        step = float(np.abs(dx).max()) if improved else 0.0
        if c > c_final:
            c = max(c_final, c / 2.0)
        elif not improved or step < 1e-7:
            break
    rf = residuals(T)[0]
    cost_final = cost(rf, c_final)
    if not np.isfinite(cost_final) or cost_final > cost_init:  # never worse than the start on its objective
        T = np.concatenate([np.asarray(poses[n], dtype=np.float64) for n in names])
        rf, cost_final = r0, cost_init
    out = {n: T[base[n]:base[n] + len(poses[n])] for n in names}
    return PoseGraphResult(out, cost_init, cost_final, it, np.linalg.norm(rf, axis=1),
                           time.perf_counter() - t_start, counts)


def anchor_keyframes(means: np.ndarray, T_sub_kf: np.ndarray, anchor_depth_m: float = 1.5) -> np.ndarray:
    """Anchor keyframe index per Gaussian centre [N, 3] (submap frame): the keyframe whose
    viewing point (camera centre + ``anchor_depth_m`` along its optical axis) is nearest."""
    from scipy.spatial import cKDTree

    T = np.asarray(T_sub_kf, dtype=np.float64)
    view_pts = T[:, :3, 3] + anchor_depth_m * T[:, :3, 2]
    if len(means) == 0:
        return np.zeros(0, dtype=np.int64)
    return cKDTree(view_pts).query(np.asarray(means, dtype=np.float64), k=1)[1].astype(np.int64)


def deform_gaussians(gaussians, T_sub_kf: np.ndarray, T_ref_kf: np.ndarray, anchor_depth_m: float = 1.5):
    """The submap's Gaussians (submap frame) in the reference frame, each moved rigidly by its
    anchor keyframe's pose: mu' = T_ref_k T_sub_k^-1 mu (rotations likewise)."""
    from cgsim.splat.gaussian_map import GaussianMap

    g = gaussians.detach()
    if len(g) == 0:
        return g
    a = anchor_keyframes(g.means.numpy(), T_sub_kf, anchor_depth_m)
    pieces, order = [], []
    for k in np.unique(a):
        idx = np.nonzero(a == k)[0]
        C = np.asarray(T_ref_kf[k], dtype=np.float64) @ se3_inverse(np.asarray(T_sub_kf[k], dtype=np.float64))
        pieces.append(g.select(idx).transform(C))
        order.append(idx)
    out = GaussianMap.concat(pieces)
    inv = np.empty(len(g), dtype=np.int64)
    inv[np.concatenate(order)] = np.arange(len(g))
    return out.select(inv)  # original Gaussian order
