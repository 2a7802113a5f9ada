"""Covisibility of many keyframe pairs at once (ours): the server's overlap graph and the
ground truth that scores it.

:func:`cgsim.models.place_recognition.covisibility` is the reference definition (one pair,
numpy): the fraction of camera a's valid pixels that, back-projected with a's metric depth
and moved into b, lie in front of b, project inside b's image and agree with b's depth there
within ``max(rel_tol * z, abs_tol)``. Scoring the overlap graph of a 60 s, three-agent
mission needs it for ~500k keyframe pairs in both directions; the per-pair numpy version
takes ~0.1 ms of set-up per call plus the arithmetic, minutes in all. :func:`covisibility_matrix`
computes the same fractions for every (a, b) of two keyframe sets in one numba pass (same
sampling, same nearest-pixel rounding, same tolerance; tests compare it with the reference
pair by pair), skipping a pair at once when all of a's points lie behind b or outside one side
of its frustum. Depth maps are read as float32 (what renders and the depth models give); the
reference casts a's depth to float64, so float64 depth with more digits can differ in the last
pixel's comparison.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["covisibility_matrix", "symmetric_covisibility_matrix"]


def _poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be [N, 4, 4] poses, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError(f"{name} has non-finite entries")
    return T


def _depths(D: np.ndarray, n: int, name: str) -> np.ndarray:
    D = np.asarray(D, dtype=np.float32)
    if D.ndim != 3 or D.shape[0] != n:
        raise ValueError(f"{name} must be [{n}, H, W] (one depth map per pose), got shape {D.shape}")
    return D


def _intrinsics(K, name: str) -> np.ndarray:
    K = np.asarray(getattr(K, "K", K), dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{name} must be a 3x3 pinhole matrix with positive focal lengths")
    return K


def _one_sided(P: np.ndarray, z: np.ndarray, axis: int, smooth: float):
    """Per pixel, the difference to the neighbour along ``axis`` on the same surface: forward or
    backward, whichever changes z less (so borders and one side of an occlusion edge still have
    one); NaN where neither neighbour is valid within ``smooth`` x z."""
    d = np.diff(P, axis=axis)                       # P[i + 1] - P[i], n - 1 along axis
    dz = np.abs(np.diff(z, axis=axis))
    ok = (np.delete(z, -1, axis=axis) > 0) & (np.delete(z, 0, axis=axis) > 0)
    pad = [(0, 0)] * P.ndim
    lo, hi = list(pad), list(pad)
    lo[axis], hi[axis] = (0, 1), (1, 0)
    fwd, bwd = np.pad(d, lo, constant_values=np.nan), np.pad(d, hi, constant_values=np.nan)
    fz = np.pad(np.where(ok, dz, np.inf), lo[:2], constant_values=np.inf)
    bz = np.pad(np.where(ok, dz, np.inf), hi[:2], constant_values=np.inf)
    use_f = fz <= bz
    out = np.where(use_f[..., None], fwd, bwd)
    bad = np.minimum(fz, bz) > smooth * np.maximum(z, 1e-9)
    out[bad] = np.nan
    return out


def _depth_normals(D: np.ndarray, K: np.ndarray, smooth: float = 0.1) -> np.ndarray:
    """Unit surface normals [H, W, 3] in the camera frame from one depth map (differences of the
    back-projected points to a neighbour on the same surface, oriented towards the camera);
    zero where no neighbour pair is on one surface (holes, isolated pixels)."""
    h, w = D.shape
    v, u = np.mgrid[0:h, 0:w]
    z = np.where(np.isfinite(D) & (D > 0), D, 0.0).astype(np.float64)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    with np.errstate(invalid="ignore"):
        c = np.cross(_one_sided(P, z, 1, smooth), _one_sided(P, z, 0, smooth))
        c *= -np.sign(np.einsum("ijk,ijk->ij", c, P))[..., None]  # towards the camera
        norm = np.linalg.norm(c, axis=-1)
    ok = (z > 0) & np.isfinite(norm) & (norm > 0)
    n = np.zeros((h, w, 3))
    n[ok] = c[ok] / norm[ok][:, None]
    return n


def _camera_points(T: np.ndarray, D: np.ndarray, K: np.ndarray, stride: int, normals: bool = False):
    """World points of every keyframe's valid sampled pixels, packed: (points [M, 3],
    start [N + 1], centre [N, 3], radius [N], normals [M, 3] world, zero = unknown; [0, 3]
    unless ``normals``) with keyframe i's points at start[i]:start[i+1]."""
    s = max(int(stride), 1)
    vv, uu = np.mgrid[0:D.shape[1]:s, 0:D.shape[2]:s]
    x_n = (uu.astype(np.float64) - K[0, 2]) / K[0, 0]
    y_n = (vv.astype(np.float64) - K[1, 2]) / K[1, 1]
    pts, nrm, start = [], [], [0]
    centre = np.zeros((len(T), 3))
    radius = np.zeros(len(T))
    for i in range(len(T)):
        z = D[i][vv, uu].astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        pc = np.stack([x_n[ok] * z[ok], y_n[ok] * z[ok], z[ok]], axis=1)
        pw = pc @ T[i, :3, :3].T + T[i, :3, 3]
        pts.append(pw)
        if normals:
            nrm.append(_depth_normals(D[i], K)[vv, uu][ok] @ T[i, :3, :3].T)
        start.append(start[-1] + len(pw))
        if len(pw):
            centre[i] = pw.mean(axis=0)
            radius[i] = np.sqrt(((pw - centre[i]) ** 2).sum(axis=1).max())
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    N = np.concatenate(nrm) if normals and nrm else np.zeros((0, 3))
    return np.ascontiguousarray(P), np.asarray(start, dtype=np.int64), centre, radius, np.ascontiguousarray(N)


def _frustum_planes(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit normals [4, 3] of the planes through b's centre bounding its image (pixel edges at
    -0.5 and W - 0.5): a point p in b's frame projects inside only if n . p >= 0 for all four."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = np.array([[fx, 0.0, cx + 0.5], [-fx, 0.0, width - 0.5 - cx],
                  [0.0, fy, cy + 0.5], [0.0, -fy, height - 0.5 - cy]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@njit(cache=True, nogil=True)
def _covisibility_kernel(P, start, centre, radius, Rcw, tcw, Db, Kb, planes, rel_tol, abs_tol, N, Cb, out):
    na = start.shape[0] - 1
    facing = N.shape[0] > 0
    nb = Rcw.shape[0]
    hb, wb = Db.shape[1], Db.shape[2]
    fx, fy, cx, cy = Kb[0, 0], Kb[1, 1], Kb[0, 2], Kb[1, 2]
    for i in range(na):
        n = start[i + 1] - start[i]
        if n == 0:
            continue
        for j in range(nb):
            R = Rcw[j]
            t = tcw[j]
            # a's points all behind b or all outside one side of b's frustum: nothing to count
            xc = R[0, 0] * centre[i, 0] + R[0, 1] * centre[i, 1] + R[0, 2] * centre[i, 2] + t[0]
            yc = R[1, 0] * centre[i, 0] + R[1, 1] * centre[i, 1] + R[1, 2] * centre[i, 2] + t[1]
            zc = R[2, 0] * centre[i, 0] + R[2, 1] * centre[i, 1] + R[2, 2] * centre[i, 2] + t[2]
            if zc + radius[i] <= 1e-6:
                continue
            outside = False
            for q in range(4):
                if planes[q, 0] * xc + planes[q, 1] * yc + planes[q, 2] * zc < -radius[i]:
                    outside = True
            if outside:
                continue
            seen = 0
            for k in range(start[i], start[i + 1]):
                x = R[0, 0] * P[k, 0] + R[0, 1] * P[k, 1] + R[0, 2] * P[k, 2] + t[0]
                y = R[1, 0] * P[k, 0] + R[1, 1] * P[k, 1] + R[1, 2] * P[k, 2] + t[1]
                z = R[2, 0] * P[k, 0] + R[2, 1] * P[k, 1] + R[2, 2] * P[k, 2] + t[2]
                if z <= 1e-6:
                    continue
                # the surface must face b too (a thin wall seen from both sides is not shared)
                if facing and (N[k, 0] * (Cb[j, 0] - P[k, 0]) + N[k, 1] * (Cb[j, 1] - P[k, 1])
                               + N[k, 2] * (Cb[j, 2] - P[k, 2])) < 0.0:
                    continue
                # pixel centres at integers (OpenCV), nearest pixel as in the reference
                iu = int(np.floor(fx * x / z + cx + 0.5))
                iv = int(np.floor(fy * y / z + cy + 0.5))
                if iu < 0 or iu >= wb or iv < 0 or iv >= hb:
                    continue
                d = Db[j, iv, iu]
                if d > 0 and abs(d - z) <= max(rel_tol * z, abs_tol):
                    seen += 1
            out[i, j] = seen / n


def covisibility_matrix(T_world_cam_a: np.ndarray, depth_a: np.ndarray, K_a, T_world_cam_b: np.ndarray,
                        depth_b: np.ndarray, K_b=None, *, rel_tol: float = 0.05, abs_tol: float = 0.10,
                        stride: int = 4, facing: bool = False) -> np.ndarray:
    """Directional covisibility of every pair: ``C[i, j]`` = the fraction of keyframe a_i's
    valid pixels (every ``stride``-th) that keyframe b_j sees, as
    :func:`cgsim.models.place_recognition.covisibility` defines it.

    T_world_cam_a [Na, 4, 4], depth_a [Na, Ha, Wa] metric z-depth (0 or non-finite = unknown),
    K_a [3, 3] (or a CameraIntrinsics); likewise for b (``K_b`` defaults to ``K_a``). Returns
    [Na, Nb] float64 in [0, 1]; 0 for a keyframe of a without valid depth.

    ``facing``: also require the surface at a's pixel (its normal from a's depth map) to face
    camera b; pixels whose normal is unknown (occlusion edges, holes) are not tested. Not part
    of the ground truth's definition: a depth tolerance wide enough for estimated depth (tens
    of cm) would otherwise count the two faces of a thin wall as one surface.
    """
    Ta = _poses(T_world_cam_a, "T_world_cam_a")
    Tb = _poses(T_world_cam_b, "T_world_cam_b")
    Da = _depths(depth_a, len(Ta), "depth_a")
    Db = np.ascontiguousarray(_depths(depth_b, len(Tb), "depth_b"))
    Ka = _intrinsics(K_a, "K_a")
    Kb = Ka if K_b is None else _intrinsics(K_b, "K_b")
    if not (rel_tol >= 0 and abs_tol >= 0):
        raise ValueError(f"rel_tol and abs_tol must be >= 0, got {rel_tol} and {abs_tol}")
    out = np.zeros((len(Ta), len(Tb)))
    if len(Ta) == 0 or len(Tb) == 0:
        return out
    P, start, centre, radius, N = _camera_points(Ta, Da, Ka, stride, normals=facing)
    Rcw = np.ascontiguousarray(np.transpose(Tb[:, :3, :3], (0, 2, 1)))
    tcw = np.ascontiguousarray(-np.einsum("nij,nj->ni", Rcw, Tb[:, :3, 3]))
    planes = _frustum_planes(Kb, Db.shape[2], Db.shape[1])
    Cb = np.ascontiguousarray(Tb[:, :3, 3])
    _covisibility_kernel(P, start, centre, radius, Rcw, tcw, Db, Kb, planes, float(rel_tol), float(abs_tol), N, Cb,
                         out)
    return out


def symmetric_covisibility_matrix(T_world_cam_a, depth_a, K_a, T_world_cam_b, depth_b, K_b=None, *,
                                  mode: str = "mean", **kw) -> np.ndarray:
    """Both directions combined as :func:`cgsim.models.place_recognition.covisibility_symmetric`
    does (``mode`` mean | min | max): [Na, Nb]."""
    if mode not in ("mean", "min", "max"):
        raise ValueError(f"mode must be 'mean', 'min' or 'max', got {mode!r}")
    K_b = K_a if K_b is None else K_b
    ab = covisibility_matrix(T_world_cam_a, depth_a, K_a, T_world_cam_b, depth_b, K_b, **kw)
    ba = covisibility_matrix(T_world_cam_b, depth_b, K_b, T_world_cam_a, depth_a, K_a, **kw).T
    if mode == "mean":
        return 0.5 * (ab + ba)
    return np.minimum(ab, ba) if mode == "min" else np.maximum(ab, ba)
