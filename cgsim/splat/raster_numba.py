"""Numba CPU rasterizer: projection, tile binning, compositing and a hand-written backward.

The pipeline (the same maths as raster_torch.py, which is the tested reference):

1. ``_project`` (prange over Gaussians): camera z first (behind / beyond ``far``: three
   FMAs and out), then a conservative box from the largest scale for means off screen,
   then the EWA 2D covariance + 0.3 px^2 dilation, conic, opacity, the opacity-aware
   extent ``qmax = 2 ln(255 o)`` and the tight pixel box of ``{q <= qmax}`` (exactly
   where ``alpha >= 1/255``).
2. ``_bin_gather`` / ``_bin_fill`` (serial counting sort): Gaussians in increasing depth
   are appended to every tile their box touches, so each tile's list is depth sorted.
3. ``_composite_fwd`` (prange over tiles): *Gaussian-major* inside a tile -- each
   Gaussian only visits the pixels of its box within the tile (rows cut to the ellipse
   for wide boxes); per-pixel state lives in tile-local arrays. Stores the final T and
   the last contributor per pixel and, when a backward will follow, a *contribution log*
   (pixel, exp(-q/2)) per (tile, Gaussian) pair.
4. ``_composite_bwd_log`` (prange over tiles): the 3DGS back-to-front walk replaying
   that log -- no row spans, q or exp recomputed -- writing per-(tile, Gaussian) pair
   gradients of (u, v, conic, z, opacity, colour). ``_composite_bwd`` is the same walk
   re-evaluating every pixel (used without a log). No atomics: results do not depend on
   the thread count; ``_reduce_pairs`` sums pairs per Gaussian serially.
5. ``_project_bwd`` (prange over visible Gaussians): chain to means/quats/log_scales/
   logits and to the world->camera rotation/translation (12 numbers per Gaussian,
   summed). Gaussians without a contribution are skipped; ``pose_only`` skips colour/
   opacity accumulation and the quaternion/scale chain.

Inputs may be float32 or float64 (read in place, no copies); all arithmetic is float64
(scalar code runs about as fast as float32 here, and the float64 gradients match the
reference to ~1e-9); image outputs and parameter gradients come back in the input dtype.
Every prange kernel also exists compiled serially (``_SER``), used for one thread.
"""

from __future__ import annotations

import math
import os
import threading
import types
import weakref
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
DILATION = 0.3
FOV_CLAMP = 1.3
SPAN_MIN_WIDTH = 6  # box rows at least this wide (+1) are cut to the ellipse

_QCAP = 2.0 * math.log(255.0) * (1.0 + 1e-6) + 1e-6  # qmax of an opacity-1 Gaussian

# exp(x) = 2^(-k/16) exp(r), |r| <= ln2/32: a 1024-entry table (8 KiB, stays in L1) and a
# degree-5 polynomial (truncation 1.4e-13 relative), evaluated Estrin-style so its
# latency is ~3 FMAs instead of a 7-deep Horner chain.
_EXP_STEPS = 16
_EXP_K = _EXP_STEPS / math.log(2.0)
_EXP_R = math.log(2.0) / _EXP_STEPS
_EXP_TAB = np.array([2.0 ** (-k / _EXP_STEPS) for k in range(64 * _EXP_STEPS)])
_EXP_KMAX = 64 * _EXP_STEPS - 1

# nogil: the kernels touch only numpy arrays, so they release the GIL and a mapping thread's
# forward/backward runs on the second core while the tracking thread renders (agents/agent.py
# ``mapping.threaded``). error_model numpy: no ZeroDivision checks.
_opts = dict(fastmath=True, cache=True, error_model="numpy", nogil=True)
# Helpers called from the kernels are inlined in numba's IR, before LLVM sees them: LLVM-level
# inlining of a separately compiled helper depends on whether that helper was compiled in this
# process or loaded from numba's on-disk cache, and under fastmath (FMA contraction) the
# kernels then rounded differently in the last bit depending on the cache's history -- enough
# to change a chaotic SLAM run's digits (docs/missions.md, "Reproducibility").
_inline_opts = dict(_opts, inline="always")


@njit(**_inline_opts)
def _exp_neg(x):
    """exp(x) for x <= 0 (0 below -44, where alpha is far under 1/255 anyway); relative
    error ~2e-13. libm exp is the single biggest cost of the inner loop."""
    k = int(-x * _EXP_K + 0.5)
    if k > _EXP_KMAX:
        return 0.0
    r = x + k * _EXP_R
    r2 = r * r
    p = (1.0 + r) + r2 * ((0.5 + r * (1.0 / 6.0)) + r2 * (1.0 / 24.0 + r * (1.0 / 120.0)))
    return p * _EXP_TAB[k]


@njit(**_opts)
def _quat_rot(qw, qx, qy, qz):
    """Normalised quaternion and its rotation matrix as a row-major 9-tuple."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if n < 1e-12:  # matches quat_to_rotmat_torch: q / clamp_min(eps) -> 0 -> identity
        inv = 0.0
    else:
        inv = 1.0 / n
    w, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
    R = (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
         2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
         2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))
    return w, x, y, z, n, R


@njit(**_inline_opts)
def _mm(A, B):
    """3x3 @ 3x3 on row-major 9-tuples."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
            A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
            A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
            A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
            A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


@njit(**_inline_opts)
def _tr(A):
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


@njit(**_opts)
def _cov_cam(W, qw, qx, qy, qz, l0, l1, l2):
    """World covariance Sigma = M M^T (M = R S) and camera covariance W Sigma W^T."""
    w, x, y, z, n, R = _quat_rot(qw, qx, qy, qz)
    s0, s1, s2 = math.exp(l0), math.exp(l1), math.exp(l2)
    M = (R[0] * s0, R[1] * s1, R[2] * s2, R[3] * s0, R[4] * s1, R[5] * s2,
         R[6] * s0, R[7] * s1, R[8] * s2)
    Sig = _mm(M, _tr(M))
    Sc = _mm(_mm(W, Sig), _tr(W))
    return w, x, y, z, n, R, s0, s1, s2, M, Sig, Sc


@njit(parallel=True, **_opts)
def _project(means, quats, log_scales, logits, Rcw, tcw, fx, fy, cx, cy, width, height,
             near, far, lims, u, v, z, conA, conB, conC, opac, qmax, bbox, radii, valid):
    """Per-Gaussian projection (see module docstring); writes the SoA outputs in place."""
    W = (Rcw[0, 0], Rcw[0, 1], Rcw[0, 2], Rcw[1, 0], Rcw[1, 1], Rcw[1, 2],
         Rcw[2, 0], Rcw[2, 1], Rcw[2, 2])
    for i in prange(means.shape[0]):
        valid[i] = False
        radii[i] = 0
        mx, my, mz = float(means[i, 0]), float(means[i, 1]), float(means[i, 2])
        pz = W[6] * mx + W[7] * my + W[8] * mz + tcw[2]
        z[i] = pz
        if not (pz > near and pz < far):  # behind / too far: 3 FMAs and out
            continue
        px = W[0] * mx + W[1] * my + W[2] * mz + tcw[0]
        py = W[3] * mx + W[4] * my + W[5] * mz + tcw[1]
        iz = 1.0 / pz
        uu = fx * px * iz + cx
        vv = fy * py * iz + cy
        rx = min(max(px * iz, -lims[0]), lims[1])
        ry = min(max(py * iz, -lims[2]), lims[3])
        # Conservative frustum cull before the covariance (most of a room map is off
        # screen): a <= |J_row0|^2 s_max^2 + 0.3 and qmax <= 2 ln 255, so this box
        # contains the exact one and culling by it changes no pixel.
        l0, l1, l2 = float(log_scales[i, 0]), float(log_scales[i, 1]), float(log_scales[i, 2])
        if uu < 0.0 or uu > width - 1 or vv < 0.0 or vv > height - 1:
            # Mean off screen: the box bound needs the largest scale.
            smax2 = math.exp(2.0 * max(l0, max(l1, l2)))
            hxb = math.sqrt(_QCAP * ((fx * iz) ** 2 * (1.0 + rx * rx) * smax2 + DILATION)) * 1.001 + 1e-3
            hyb = math.sqrt(_QCAP * ((fy * iz) ** 2 * (1.0 + ry * ry) * smax2 + DILATION)) * 1.001 + 1e-3
            if uu + hxb < 0.0 or uu - hxb > width - 1 or vv + hyb < 0.0 or vv - hyb > height - 1:
                continue
        o = 1.0 / (1.0 + math.exp(-float(logits[i])))
        opac[i] = o
        if o < ALPHA_MIN:
            continue
        j00, j02 = fx * iz, -fx * rx * iz
        j11, j12 = fy * iz, -fy * ry * iz
        res = _cov_cam(W, float(quats[i, 0]), float(quats[i, 1]), float(quats[i, 2]),
                       float(quats[i, 3]), l0, l1, l2)
        Sc = res[11]
        # Sigma' = J Sc J^T with J = [[j00, 0, j02], [0, j11, j12]].
        a = j00 * (j00 * Sc[0] + j02 * Sc[2]) + j02 * (j00 * Sc[6] + j02 * Sc[8]) + DILATION
        b = j00 * (j11 * Sc[1] + j12 * Sc[2]) + j02 * (j11 * Sc[7] + j12 * Sc[8])
        c = j11 * (j11 * Sc[4] + j12 * Sc[5]) + j12 * (j11 * Sc[7] + j12 * Sc[8]) + DILATION
        det = a * c - b * b
        if not (det > 0.0):
            continue
        idet = 1.0 / det
        qm = 2.0 * math.log(255.0 * o) * (1.0 + 1e-6) + 1e-6
        hx = math.sqrt(qm * a)
        hy = math.sqrt(qm * c)
        if not (math.isfinite(hx) and math.isfinite(hy) and math.isfinite(uu) and math.isfinite(vv)):
            continue
        if uu + hx < 0.0 or uu - hx > width - 1 or vv + hy < 0.0 or vv - hy > height - 1:
            continue
        x0 = int(math.ceil(max(uu - hx, 0.0)))
        x1 = int(math.floor(min(uu + hx, width - 1.0)))
        y0 = int(math.ceil(max(vv - hy, 0.0)))
        y1 = int(math.floor(min(vv + hy, height - 1.0)))
        if x1 < x0 or y1 < y0:
            continue
        u[i], v[i] = uu, vv
        conA[i], conB[i], conC[i] = c * idet, -b * idet, a * idet
        qmax[i] = qm
        bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3] = x0, x1, y0, y1
        radii[i] = int(math.ceil(min(max(hx, hy), 1e9)))
        valid[i] = True


@njit(parallel=True, **_opts)
def _plane_slopes(means, quats, log_scales, Rcw, tcw, fx, fy, cx, cy, valid, flat_max, reach, slope):
    """Per-Gaussian planar-depth terms for ``forward(..., planar_depth=True)``.

    A flat Gaussian (smallest scale <= ``flat_max`` x the middle one) is a piece of the plane
    through its mean mu with its shortest axis as normal n (camera frame). Along the ray of
    pixel (u, v) that plane lies at z = d / (n . r), r = ((u - cx) / fx, (v - cy) / fy, 1),
    d = n . mu, i.e. z = d / (a u + b v + c) with a = n_x / fx, b = n_y / fy and
    c = n_z - a cx - b cy. ``slope`` [N, 5] gets (a, b, c, d, e): the compositing uses the
    plane depth where it lies within e of the centre depth (e = 3 x the largest scale +
    ``reach`` x the centre depth: the splat's own extent, plus the depth a pixel's footprint
    spans on a grazing surface) and clamps it there. Non-flat Gaussians and planes seen
    nearly edge-on (|n . mu| < 0.02 |mu|) keep their centre depth (all zero)."""
    for i in prange(means.shape[0]):
        for k in range(5):
            slope[i, k] = 0.0
        if not valid[i]:
            continue
        l0, l1, l2 = float(log_scales[i, 0]), float(log_scales[i, 1]), float(log_scales[i, 2])
        kmin = 0 if (l0 <= l1 and l0 <= l2) else (1 if l1 <= l2 else 2)
        lmin = min(l0, min(l1, l2))
        lmax = max(l0, max(l1, l2))
        lmid = l0 + l1 + l2 - lmin - lmax
        if lmin - lmid > math.log(flat_max):
            continue
        R = _quat_rot(float(quats[i, 0]), float(quats[i, 1]), float(quats[i, 2]), float(quats[i, 3]))[5]
        nwx, nwy, nwz = R[kmin], R[3 + kmin], R[6 + kmin]        # column kmin: the normal
        ncx = Rcw[0, 0] * nwx + Rcw[0, 1] * nwy + Rcw[0, 2] * nwz
        ncy = Rcw[1, 0] * nwx + Rcw[1, 1] * nwy + Rcw[1, 2] * nwz
        ncz = Rcw[2, 0] * nwx + Rcw[2, 1] * nwy + Rcw[2, 2] * nwz
        mx, my, mz = float(means[i, 0]), float(means[i, 1]), float(means[i, 2])
        px = Rcw[0, 0] * mx + Rcw[0, 1] * my + Rcw[0, 2] * mz + tcw[0]
        py = Rcw[1, 0] * mx + Rcw[1, 1] * my + Rcw[1, 2] * mz + tcw[1]
        pz = Rcw[2, 0] * mx + Rcw[2, 1] * my + Rcw[2, 2] * mz + tcw[2]
        d = ncx * px + ncy * py + ncz * pz
        if abs(d) < 0.02 * math.sqrt(px * px + py * py + pz * pz):
            continue
        a, b = ncx / fx, ncy / fy
        slope[i, 0] = a
        slope[i, 1] = b
        slope[i, 2] = ncz - a * cx - b * cy
        slope[i, 3] = d
        slope[i, 4] = 3.0 * math.exp(lmax) + reach * pz


@njit(**_opts)
def _bin_gather(order, bbox, u, v, z, conA, conB, conC, opac, qmax, colors, tile, ntx,
                soa, box, start, log_start, slope, plane, planar):
    """Gather the visible Gaussians and count (tile, Gaussian) pairs.

    ``order`` [V] holds the visible Gaussians in increasing depth; rank r = position in it.
    Fills the depth-sorted SoA table ``soa`` [V, 11] = (u, v, z, A, B, C, opacity, qmax,
    r, g, b), ``box`` [V, 4] and, for a planar-depth render (``planar``; ``slope`` [N, 5] per
    Gaussian), ``plane`` [V, 5] in the same order (kept out of ``soa`` so the normal render
    reads no more memory per pair than before); ``start`` [ntiles + 1] becomes the prefix
    sums of pairs per tile and ``log_start`` [ntiles + 1] the prefix sums of each tile's sum of
    (box ∩ tile) areas, an upper bound on its contributions that sizes the forward's
    contribution log. Returns the number of pairs.
    """
    ntiles = start.shape[0] - 1
    nv = order.shape[0]
    start[:] = 0
    log_start[:] = 0
    for k in range(nv):
        g = order[k]
        soa[k, 0], soa[k, 1], soa[k, 2] = u[g], v[g], z[g]
        soa[k, 3], soa[k, 4], soa[k, 5] = conA[g], conB[g], conC[g]
        soa[k, 6], soa[k, 7] = opac[g], qmax[g]
        soa[k, 8], soa[k, 9], soa[k, 10] = colors[g, 0], colors[g, 1], colors[g, 2]
        if planar:
            for c in range(5):
                plane[k, c] = slope[g, c]
        bx0, bx1, by0, by1 = bbox[g, 0], bbox[g, 1], bbox[g, 2], bbox[g, 3]
        box[k, 0], box[k, 1], box[k, 2], box[k, 3] = bx0, bx1, by0, by1
        for ty in range(by0 // tile, by1 // tile + 1):
            hy = min(by1, ty * tile + tile - 1) - max(by0, ty * tile) + 1
            for tx in range(bx0 // tile, bx1 // tile + 1):
                t = ty * ntx + tx
                start[t + 1] += 1
                log_start[t + 1] += hy * (min(bx1, tx * tile + tile - 1) - max(bx0, tx * tile) + 1)
    for t in range(ntiles):
        start[t + 1] += start[t]
        log_start[t + 1] += log_start[t]
    return start[ntiles]


@njit(**_opts)
def _bin_fill(box, tile, ntx, start, fill, pairs):
    """Counting-sort pass 2: append each rank to every tile its box touches, so each
    tile's list ``pairs[start[t]:start[t + 1]]`` is front to back. ``fill`` is scratch."""
    fill[:] = start[:-1]
    for k in range(box.shape[0]):
        for ty in range(box[k, 2] // tile, box[k, 3] // tile + 1):
            for tx in range(box[k, 0] // tile, box[k, 1] // tile + 1):
                t = ty * ntx + tx
                pairs[fill[t]] = k
                fill[t] += 1


@njit(**_inline_opts)
def _row_span(gu, A, invA, Bdy, Cdy2, qm, x0, x1):
    """Pixel columns [xa, xb] of one row where q = A dx^2 + 2 Bdy dx + Cdy2 <= qm.

    Solving the quadratic skips the bbox corners outside the ellipse; the 1e-4 px margin
    keeps it conservative (the exact ``q <= qm`` and alpha tests still run per pixel).
    """
    disc = Bdy * Bdy - A * (Cdy2 - qm)
    if disc < 0.0:
        return 0, -1
    sq = math.sqrt(disc)
    lo = gu + (-Bdy - sq) * invA - 1e-4
    hi = gu + (-Bdy + sq) * invA + 1e-4
    xa = x0 if lo <= x0 else int(math.ceil(lo))
    xb = x1 if hi >= x1 else int(math.floor(hi))
    return xa, xb


@njit(parallel=True, **_opts)
def _composite_fwd(start, pairs, soa, box, width, height, tile, ntx,
                   out_color, out_dacc, out_O, out_T, out_last, tile_jmax, n_eval,
                   record, log_start, log_code, log_G, pair_end, planar, plane):
    """Front-to-back compositing per tile; see module docstring.

    ``planar``: accumulate each Gaussian's plane depth at the pixel (``plane`` [V, 5],
    :func:`_plane_slopes`) instead of its centre depth (forward only: the backward
    differentiates the centre depth).

    ``out_color``/``out_dacc``/``out_O`` are in the caller's dtype (float32 or float64;
    the accumulation is float64 in tile-local arrays); ``out_T`` (float64) and
    ``out_last`` are for the backward.

    With ``record`` every contribution (pixel, Gaussian) is appended to the tile's slice
    of the log: ``log_code = (y_local << 16) | x_local`` and ``log_G = exp(-q/2)``; pair
    j's entries end at ``pair_end[j]`` (they start where pair j-1's end, or at
    ``log_start[t]``). The backward then replays exactly these contributions instead of
    re-solving row spans and re-evaluating q and exp.
    """
    ntiles = start.shape[0] - 1
    for t in prange(ntiles):
        X0 = (t % ntx) * tile
        Y0 = (t // ntx) * tile
        X1 = min(X0 + tile, width) - 1
        Y1 = min(Y0 + tile, height) - 1
        tw = X1 - X0 + 1
        npix = tw * (Y1 - Y0 + 1)
        T = np.ones(npix)
        cr = np.zeros(npix)
        cg = np.zeros(npix)
        cb = np.zeros(npix)
        da = np.zeros(npix)
        last = np.full(npix, -1, np.int32)
        done = np.zeros(npix, np.bool_)
        ndone = 0
        evals = 0
        jmax = -1
        fill = log_start[t]
        for j in range(start[t], start[t + 1]):
            k = pairs[j]
            x0 = max(box[k, 0], X0)
            x1 = min(box[k, 1], X1)
            y0 = max(box[k, 2], Y0)
            y1 = min(box[k, 3], Y1)
            gu, gv, gz = soa[k, 0], soa[k, 1], soa[k, 2]
            A, B, C, o, qm = soa[k, 3], soa[k, 4], soa[k, 5], soa[k, 6], soa[k, 7]
            invA = 1.0 / A
            # Narrow boxes: evaluating the whole row (q > qm rejects the corners) is
            # cheaper than a sqrt per row; measured ~15% on the room scene.
            span = x1 - x0 >= SPAN_MIN_WIDTH
            r, gg, bb = soa[k, 8], soa[k, 9], soa[k, 10]
            pa = pb = pc = pd = pe = 0.0
            if planar:
                pa, pb, pc, pd, pe = plane[k, 0], plane[k, 1], plane[k, 2], plane[k, 3], plane[k, 4]
            for py in range(y0, y1 + 1):
                dy = py - gv
                by = 2.0 * B * dy
                cy = C * dy * dy
                if span:
                    xa, xb = _row_span(gu, A, invA, B * dy, cy, qm, x0, x1)
                else:
                    xa, xb = x0, x1
                row = (py - Y0) * tw - X0
                for px in range(xa, xb + 1):
                    p = row + px
                    if done[p]:
                        continue
                    dx = px - gu
                    q = (A * dx + by) * dx + cy
                    evals += 1
                    if q > qm:
                        continue
                    G = _exp_neg(-0.5 * q)
                    alpha = min(o * G, ALPHA_MAX)
                    if alpha < ALPHA_MIN:
                        continue
                    Tp = T[p]
                    nT = Tp * (1.0 - alpha)
                    if nT < T_MIN:
                        done[p] = True
                        ndone += 1
                        continue
                    if record:
                        log_code[fill] = ((py - Y0) << 16) | (px - X0)
                        log_G[fill] = G
                        fill += 1
                    w = alpha * Tp
                    cr[p] += w * r
                    cg[p] += w * gg
                    cb[p] += w * bb
                    if planar and pe > 0.0:
                        den = pa * px + pb * py + pc
                        zp = pd / den if den * pd > 0.0 else gz + pe
                        da[p] += w * min(max(zp, gz - pe), gz + pe)
                    else:
                        da[p] += w * gz
                    T[p] = nT
                    last[p] = j
                    jmax = j
            if record:
                pair_end[j] = fill
            if ndone == npix:
                break
        for py in range(Y0, Y1 + 1):
            for px in range(X0, X1 + 1):
                p = (py - Y0) * tw + px - X0
                out_color[py, px, 0] = cr[p]
                out_color[py, px, 1] = cg[p]
                out_color[py, px, 2] = cb[p]
                out_dacc[py, px] = da[p]
                out_O[py, px] = 1.0 - T[p]
                out_T[py, px] = T[p]
                out_last[py, px] = last[p]
        tile_jmax[t] = jmax
        n_eval[t] = evals


@njit(parallel=True, **_opts)
def _composite_bwd(start, pairs, soa, box, width, height, tile, ntx, T_final, last_px,
                   tile_jmax, gC, gD, gO, pose_only, pair_grads, n_eval):
    """Back-to-front walk per tile writing pair gradients.

    pair_grads[j] = dL/d(u, v, A, B, C, z, opacity, r, g, b) of pair j's Gaussian from
    pixels of pair j's tile; pairs past the tile's last contributor are not written.
    ``gD`` is dL/d(depth_acc), ``gO`` dL/d(opacity).
    """
    ntiles = start.shape[0] - 1
    for t in prange(ntiles):
        jmax = tile_jmax[t]
        if jmax < 0:
            continue
        X0 = (t % ntx) * tile
        Y0 = (t // ntx) * tile
        X1 = min(X0 + tile, width) - 1
        Y1 = min(Y0 + tile, height) - 1
        tw = X1 - X0 + 1
        npix = tw * (Y1 - Y0 + 1)
        T = np.empty(npix)
        Q = np.zeros(npix)
        last = np.empty(npix, np.int32)
        gr = np.empty(npix)
        gg = np.empty(npix)
        gb = np.empty(npix)
        gd = np.empty(npix)
        go = np.empty(npix)
        for py in range(Y0, Y1 + 1):
            for px in range(X0, X1 + 1):
                p = (py - Y0) * tw + px - X0
                T[p] = T_final[py, px]
                last[p] = last_px[py, px]
                gr[p] = float(gC[py, px, 0])
                gg[p] = float(gC[py, px, 1])
                gb[p] = float(gC[py, px, 2])
                gd[p] = float(gD[py, px])
                go[p] = float(gO[py, px])
        evals = 0
        for j in range(jmax, start[t] - 1, -1):
            k = pairs[j]
            x0 = max(box[k, 0], X0)
            x1 = min(box[k, 1], X1)
            y0 = max(box[k, 2], Y0)
            y1 = min(box[k, 3], Y1)
            gu, gv, gz = soa[k, 0], soa[k, 1], soa[k, 2]
            A, B, C, o, qm = soa[k, 3], soa[k, 4], soa[k, 5], soa[k, 6], soa[k, 7]
            invA = 1.0 / A
            # Narrow boxes: evaluating the whole row (q > qm rejects the corners) is
            # cheaper than a sqrt per row; measured ~15% on the room scene.
            span = x1 - x0 >= SPAN_MIN_WIDTH
            cr, cgr, cbl = soa[k, 8], soa[k, 9], soa[k, 10]
            a_u = 0.0
            a_v = 0.0
            a_A = 0.0
            a_B = 0.0
            a_C = 0.0
            a_z = 0.0
            a_o = 0.0
            a_r = 0.0
            a_g = 0.0
            a_b = 0.0
            for py in range(y0, y1 + 1):
                dy = py - gv
                by = 2.0 * B * dy
                cy = C * dy * dy
                if span:
                    xa, xb = _row_span(gu, A, invA, B * dy, cy, qm, x0, x1)
                else:
                    xa, xb = x0, x1
                row = (py - Y0) * tw - X0
                for px in range(xa, xb + 1):
                    p = row + px
                    if j > last[p]:
                        continue
                    dx = px - gu
                    q = (A * dx + by) * dx + cy
                    evals += 1
                    if q > qm:
                        continue
                    G = _exp_neg(-0.5 * q)
                    araw = o * G
                    alpha = min(araw, ALPHA_MAX)
                    if alpha < ALPHA_MIN:
                        continue
                    oma = 1.0 - alpha
                    Ti = T[p] / oma
                    wgt = alpha * Ti
                    gf = gr[p] * cr + gg[p] * cgr + gb[p] * cbl + gd[p] * gz + go[p]
                    dLda = Ti * gf - Q[p] / oma
                    Q[p] += gf * wgt
                    T[p] = Ti
                    a_z += gd[p] * wgt
                    if not pose_only:
                        a_r += gr[p] * wgt
                        a_g += gg[p] * wgt
                        a_b += gb[p] * wgt
                    if araw <= ALPHA_MAX:  # the 0.99 clamp has zero derivative
                        if not pose_only:
                            a_o += dLda * G
                        dLdq = -0.5 * alpha * dLda
                        a_A += dLdq * dx * dx
                        a_B += 2.0 * dLdq * dx * dy
                        a_C += dLdq * dy * dy
                        a_u -= dLdq * 2.0 * (A * dx + B * dy)
                        a_v -= dLdq * 2.0 * (B * dx + C * dy)
            pg = pair_grads[j]
            pg[0], pg[1], pg[2], pg[3], pg[4] = a_u, a_v, a_A, a_B, a_C
            pg[5], pg[6], pg[7], pg[8], pg[9] = a_z, a_o, a_r, a_g, a_b
        n_eval[t] = evals


@njit(parallel=True, **_opts)
def _composite_bwd_log(start, pairs, soa, width, height, tile, ntx, T_final, last_px,
                       tile_jmax, log_start, log_code, log_G, pair_end, gC, gD, gO,
                       pose_only, pair_grads, n_eval):
    """:func:`_composite_bwd` replaying the forward's contribution log: the same
    contributions in the same back-to-front order with the same G = exp(-q/2), so the
    result is bit-identical, but without row spans, q, exp or the per-pixel ``last`` test.
    """
    ntiles = start.shape[0] - 1
    for t in prange(ntiles):
        jmax = tile_jmax[t]
        if jmax < 0:
            continue
        X0 = (t % ntx) * tile
        Y0 = (t // ntx) * tile
        X1 = min(X0 + tile, width) - 1
        Y1 = min(Y0 + tile, height) - 1
        tw = X1 - X0 + 1
        npix = tw * (Y1 - Y0 + 1)
        T = np.empty(npix)
        Q = np.zeros(npix)
        gr = np.empty(npix)
        gg = np.empty(npix)
        gb = np.empty(npix)
        gd = np.empty(npix)
        go = np.empty(npix)
        for py in range(Y0, Y1 + 1):
            for px in range(X0, X1 + 1):
                p = (py - Y0) * tw + px - X0
                T[p] = T_final[py, px]
                gr[p] = float(gC[py, px, 0])
                gg[p] = float(gC[py, px, 1])
                gb[p] = float(gC[py, px, 2])
                gd[p] = float(gD[py, px])
                go[p] = float(gO[py, px])
        evals = 0
        for j in range(jmax, start[t] - 1, -1):
            k = pairs[j]
            e1 = pair_end[j]
            e0 = log_start[t] if j == start[t] else pair_end[j - 1]
            gu, gv, gz = soa[k, 0], soa[k, 1], soa[k, 2]
            A, B, C, o = soa[k, 3], soa[k, 4], soa[k, 5], soa[k, 6]
            cr, cgr, cbl = soa[k, 8], soa[k, 9], soa[k, 10]
            a_u = 0.0
            a_v = 0.0
            a_A = 0.0
            a_B = 0.0
            a_C = 0.0
            a_z = 0.0
            a_o = 0.0
            a_r = 0.0
            a_g = 0.0
            a_b = 0.0
            evals += e1 - e0
            for e in range(e0, e1):
                code = log_code[e]
                ly = code >> 16
                lx = code & 0xFFFF
                p = ly * tw + lx
                G = log_G[e]
                araw = o * G
                alpha = min(araw, ALPHA_MAX)
                oma = 1.0 - alpha
                Ti = T[p] / oma
                wgt = alpha * Ti
                gf = gr[p] * cr + gg[p] * cgr + gb[p] * cbl + gd[p] * gz + go[p]
                dLda = Ti * gf - Q[p] / oma
                Q[p] += gf * wgt
                T[p] = Ti
                a_z += gd[p] * wgt
                if not pose_only:
                    a_r += gr[p] * wgt
                    a_g += gg[p] * wgt
                    a_b += gb[p] * wgt
                if araw <= ALPHA_MAX:  # the 0.99 clamp has zero derivative
                    dx = (X0 + lx) - gu  # as px - gu in the forward
                    dy = (Y0 + ly) - gv
                    if not pose_only:
                        a_o += dLda * G
                    dLdq = -0.5 * alpha * dLda
                    a_A += dLdq * dx * dx
                    a_B += 2.0 * dLdq * dx * dy
                    a_C += dLdq * dy * dy
                    a_u -= dLdq * 2.0 * (A * dx + B * dy)
                    a_v -= dLdq * 2.0 * (B * dx + C * dy)
            pg = pair_grads[j]
            pg[0], pg[1], pg[2], pg[3], pg[4] = a_u, a_v, a_A, a_B, a_C
            pg[5], pg[6], pg[7], pg[8], pg[9] = a_z, a_o, a_r, a_g, a_b
        n_eval[t] = evals


@njit(**_opts)
def _reduce_pairs(start, pairs, pair_grads, tile_jmax, out):
    """Sum pair gradients per visible Gaussian (rank) into ``out`` [nv, 10] (zeroed
    here); pairs past a tile's last contributor were never written (their gradient is
    zero) and are skipped. Serial, so the sums do not depend on the thread count."""
    out[:] = 0.0
    for t in range(start.shape[0] - 1):
        for j in range(start[t], tile_jmax[t] + 1):
            k = pairs[j]
            for c in range(pair_grads.shape[1]):
                out[k, c] += pair_grads[j, c]


@njit(**_opts)
def _sum_rows(a):
    out = np.zeros(a.shape[1])
    for i in range(a.shape[0]):
        for c in range(a.shape[1]):
            out[c] += a[i, c]
    return out


@njit(parallel=True, **_opts)
def _project_bwd(means, quats, log_scales, logits, Rcw, tcw, fx, fy, lims, order, g2d,
                 pose_only, g_means, g_quats, g_logs, g_logits, g_colors, g_pose):
    """Chain the visible Gaussians' 2D gradients to the parameters and to (R_cw, t_cw).

    Rank r is the r-th visible Gaussian in depth order, i = order[r] its index.
    g2d[r] = dL/d(u, v, A, B, C, z, opacity, r, g, b); g_pose[r] = dL/d(R_cw row-major,
    t_cw). The parameter gradients are written at row i (untouched when ``pose_only``).
    """
    W = (Rcw[0, 0], Rcw[0, 1], Rcw[0, 2], Rcw[1, 0], Rcw[1, 1], Rcw[1, 2],
         Rcw[2, 0], Rcw[2, 1], Rcw[2, 2])
    for r in prange(order.shape[0]):
        i = order[r]
        gu, gv, gA, gB, gC, gzd = g2d[r, 0], g2d[r, 1], g2d[r, 2], g2d[r, 3], g2d[r, 4], g2d[r, 5]
        gp = g_pose[r]
        if (gu == 0.0 and gv == 0.0 and gA == 0.0 and gB == 0.0 and gC == 0.0 and gzd == 0.0
                and (pose_only or (g2d[r, 6] == 0.0 and g2d[r, 7] == 0.0 and g2d[r, 8] == 0.0
                                   and g2d[r, 9] == 0.0))):
            # No contribution (occluded, or behind the last contributor everywhere): every
            # gradient of this Gaussian is 0 (the chain is linear in g2d); skip its chain.
            for c in range(12):
                gp[c] = 0.0
            continue
        mx, my, mz = float(means[i, 0]), float(means[i, 1]), float(means[i, 2])
        px = W[0] * mx + W[1] * my + W[2] * mz + tcw[0]
        py = W[3] * mx + W[4] * my + W[5] * mz + tcw[1]
        pz = W[6] * mx + W[7] * my + W[8] * mz + tcw[2]
        iz = 1.0 / pz
        rxu = px * iz
        ryu = py * iz
        rx = min(max(rxu, -lims[0]), lims[1])
        ry = min(max(ryu, -lims[2]), lims[3])
        cl_x = rx != rxu
        cl_y = ry != ryu
        j00, j02 = fx * iz, -fx * rx * iz
        j11, j12 = fy * iz, -fy * ry * iz
        (qw, qx, qy, qz, qn, R, s0, s1, s2, M, Sig, Sc) = _cov_cam(
            W, float(quats[i, 0]), float(quats[i, 1]), float(quats[i, 2]), float(quats[i, 3]),
            float(log_scales[i, 0]), float(log_scales[i, 1]), float(log_scales[i, 2]))
        a = j00 * (j00 * Sc[0] + j02 * Sc[2]) + j02 * (j00 * Sc[6] + j02 * Sc[8]) + DILATION
        b = j00 * (j11 * Sc[1] + j12 * Sc[2]) + j02 * (j11 * Sc[7] + j12 * Sc[8])
        c = j11 * (j11 * Sc[4] + j12 * Sc[5]) + j12 * (j11 * Sc[7] + j12 * Sc[8]) + DILATION
        idet = 1.0 / (a * c - b * b)
        X0, X1, X2 = c * idet, -b * idet, a * idet  # conic [[X0, X1], [X1, X2]]
        # G' = -X G_X X with G_X = [[gA, gB/2], [gB/2, gC]] (B appears twice in q).
        hb = 0.5 * gB
        P00 = gA * X0 + hb * X1
        P01 = gA * X1 + hb * X2
        P10 = hb * X0 + gC * X1
        P11 = hb * X1 + gC * X2
        G00 = -(X0 * P00 + X1 * P10)
        G01 = -(X0 * P01 + X1 * P11)
        G11 = -(X1 * P01 + X2 * P11)
        # G_c = J^T G' J (3x3, symmetric), J = [[j00, 0, j02], [0, j11, j12]].
        Gc = (j00 * G00 * j00, j00 * G01 * j11, j00 * (G00 * j02 + G01 * j12),
              0.0, j11 * G11 * j11, j11 * (G01 * j02 + G11 * j12),
              0.0, 0.0, j02 * (G00 * j02 + G01 * j12) + j12 * (G01 * j02 + G11 * j12))
        Gc = (Gc[0], Gc[1], Gc[2], Gc[1], Gc[4], Gc[5], Gc[2], Gc[5], Gc[8])
        # dL/dJ = 2 G' J Sc (only the non-zero entries of J matter).
        JS0 = (j00 * Sc[0] + j02 * Sc[6], j00 * Sc[1] + j02 * Sc[7], j00 * Sc[2] + j02 * Sc[8])
        JS1 = (j11 * Sc[3] + j12 * Sc[6], j11 * Sc[4] + j12 * Sc[7], j11 * Sc[5] + j12 * Sc[8])
        gJ00 = 2.0 * (G00 * JS0[0] + G01 * JS1[0])
        gJ02 = 2.0 * (G00 * JS0[2] + G01 * JS1[2])
        gJ11 = 2.0 * (G01 * JS0[1] + G11 * JS1[1])
        gJ12 = 2.0 * (G01 * JS0[2] + G11 * JS1[2])
        # Camera point gradient: mean2d, depth and J(p).
        gpx = gu * fx * iz
        gpy = gv * fy * iz
        gpz = gzd - gu * fx * px * iz * iz - gv * fy * py * iz * iz
        gpz += -gJ00 * fx * iz * iz - gJ11 * fy * iz * iz
        # J02 = -fx rx / z, rx = x / z unless clamped.
        if cl_x:
            gpz += gJ02 * fx * rx * iz * iz
        else:
            gpx += -gJ02 * fx * iz * iz
            gpz += gJ02 * 2.0 * fx * rx * iz * iz
        if cl_y:
            gpz += gJ12 * fy * ry * iz * iz
        else:
            gpy += -gJ12 * fy * iz * iz
            gpz += gJ12 * 2.0 * fy * ry * iz * iz
        # dL/dW = g_p mu^T + 2 G_c W Sigma; dL/dt = g_p.
        GWS = _mm(_mm(Gc, W), Sig)
        gp[0] = gpx * mx + 2.0 * GWS[0]
        gp[1] = gpx * my + 2.0 * GWS[1]
        gp[2] = gpx * mz + 2.0 * GWS[2]
        gp[3] = gpy * mx + 2.0 * GWS[3]
        gp[4] = gpy * my + 2.0 * GWS[4]
        gp[5] = gpy * mz + 2.0 * GWS[5]
        gp[6] = gpz * mx + 2.0 * GWS[6]
        gp[7] = gpz * my + 2.0 * GWS[7]
        gp[8] = gpz * mz + 2.0 * GWS[8]
        gp[9], gp[10], gp[11] = gpx, gpy, gpz
        if pose_only:
            continue
        g_means[i, 0] = W[0] * gpx + W[3] * gpy + W[6] * gpz
        g_means[i, 1] = W[1] * gpx + W[4] * gpy + W[7] * gpz
        g_means[i, 2] = W[2] * gpx + W[5] * gpy + W[8] * gpz
        o = 1.0 / (1.0 + math.exp(-float(logits[i])))
        g_logits[i] = g2d[r, 6] * o * (1.0 - o)
        g_colors[i, 0], g_colors[i, 1], g_colors[i, 2] = g2d[r, 7], g2d[r, 8], g2d[r, 9]
        # G_Sigma = W^T G_c W; dL/dM = 2 G_Sigma M; M = R diag(s).
        GS = _mm(_mm(_tr(W), Gc), W)
        gM = _mm(GS, M)
        gM = (2.0 * gM[0], 2.0 * gM[1], 2.0 * gM[2], 2.0 * gM[3], 2.0 * gM[4], 2.0 * gM[5],
              2.0 * gM[6], 2.0 * gM[7], 2.0 * gM[8])
        g_logs[i, 0] = (gM[0] * R[0] + gM[3] * R[3] + gM[6] * R[6]) * s0
        g_logs[i, 1] = (gM[1] * R[1] + gM[4] * R[4] + gM[7] * R[7]) * s1
        g_logs[i, 2] = (gM[2] * R[2] + gM[5] * R[5] + gM[8] * R[8]) * s2
        gR = (gM[0] * s0, gM[1] * s1, gM[2] * s2, gM[3] * s0, gM[4] * s1, gM[5] * s2,
              gM[6] * s0, gM[7] * s1, gM[8] * s2)
        # dR/d(w, x, y, z) of the normalised quaternion.
        gw = 2.0 * (-qz * gR[1] + qy * gR[2] + qz * gR[3] - qx * gR[5] - qy * gR[6] + qx * gR[7])
        gx = 2.0 * (qy * gR[1] + qz * gR[2] + qy * gR[3] - 2.0 * qx * gR[4] - qw * gR[5]
                    + qz * gR[6] + qw * gR[7] - 2.0 * qx * gR[8])
        gy = 2.0 * (-2.0 * qy * gR[0] + qx * gR[1] + qw * gR[2] + qx * gR[3] + qz * gR[5]
                    - qw * gR[6] + qz * gR[7] - 2.0 * qy * gR[8])
        gz = 2.0 * (-2.0 * qz * gR[0] - qw * gR[1] + qx * gR[2] + qw * gR[3] - 2.0 * qz * gR[4]
                    + qy * gR[5] + qx * gR[6] + qy * gR[7])
        if qn >= 1e-12:
            dot = qw * gw + qx * gx + qy * gy + qz * gz
            inv = 1.0 / qn
            g_quats[i, 0] = (gw - qw * dot) * inv
            g_quats[i, 1] = (gx - qx * dot) * inv
            g_quats[i, 2] = (gy - qy * dot) * inv
            g_quats[i, 3] = (gz - qz * dot) * inv


@njit(cache=True, nogil=True)  # no fastmath: it would fold x * 0 to 0
def _nonfinite(a):
    """True when the (any-shape, contiguous) float array holds a NaN or an inf.

    ``x * 0`` is 0 for finite x and NaN otherwise, so one vectorised sum answers it
    (~30 us for 100k Gaussians' worth of a field, no temporary arrays).
    """
    f = a.reshape(-1)
    acc = 0.0
    for i in range(f.shape[0]):
        acc += f[i] * 0.0
    return acc != 0.0


# ---------------------------------------------------------------- serial variants

def _serial(par):
    """The same kernel compiled without ``parallel`` (prange runs as range), under its own
    name so numba's on-disk cache keeps the two apart. One thread uses these: they never
    start numba's thread pool, which, once started, fought torch's OpenMP threads on the
    2-core VMs (a pose step went from 20 to 70 ms CPU with torch at 2 threads)."""
    return _clone(par, "_serial", _opts, _SERIAL_HELPERS)


def _clone(disp, suffix, opts, helpers=None):
    """Compile ``disp``'s Python function again under ``name + suffix`` with ``opts``, its
    global helper names rebound to ``helpers`` (name -> dispatcher)."""
    py = disp.py_func
    glb = py.__globals__
    if helpers:
        glb = dict(glb)
        glb.update(helpers)
    fn = types.FunctionType(py.__code__, glb, py.__name__ + suffix, py.__defaults__, py.__closure__)
    fn.__qualname__ = py.__qualname__ + suffix
    fn.__doc__ = py.__doc__
    return njit(**opts)(fn)


# The serial kernels inline every helper in numba's IR (see _inline_opts). The parallel ones
# keep _quat_rot/_cov_cam as calls: inlined into a prange body, their tuple returns trip an
# assertion in numba's parfor array analysis (numba 0.68).
_quat_rot_inline = _clone(_quat_rot, "_inline", _inline_opts)
_SERIAL_HELPERS = {"_quat_rot": _quat_rot_inline,
                   "_cov_cam": _clone(_cov_cam, "_inline", _inline_opts, {"_quat_rot": _quat_rot_inline})}


_PAR = dict(project=_project, plane_slopes=_plane_slopes, composite_fwd=_composite_fwd,
            composite_bwd=_composite_bwd, composite_bwd_log=_composite_bwd_log, project_bwd=_project_bwd)
_SER = {k: _serial(f) for k, f in _PAR.items()}


# ---------------------------------------------------------------- threads

THREADS_ENV = "CGSIM_RASTER_THREADS"


def default_threads() -> int:
    """Threads the kernels use: ``$CGSIM_RASTER_THREADS`` if set, else 1 on machines with
    <= 2 CPUs (measured: 2 threads were 2-5x slower than 1 on the shared 2-core VMs, with
    either the OpenMP or the workqueue layer), else numba's own default. Never more than
    numba's pool (``NUMBA_NUM_THREADS``)."""
    import numba
    env = os.environ.get(THREADS_ENV, "").strip()
    if env:
        try:
            want = int(env)
        except ValueError:
            raise ValueError(f"{THREADS_ENV} must be an integer, got {env!r}") from None
    else:
        want = 1 if (os.cpu_count() or 1) <= 2 else numba.config.NUMBA_NUM_THREADS
    return max(1, min(want, numba.config.NUMBA_NUM_THREADS))


_threads_override: int | None = None
_serial_for_one = True


def set_threads(n: int | None, serial: bool = True) -> None:
    """Force the kernels' thread count (None: back to :func:`default_threads`). Results
    do not depend on the count (no atomics, serial reductions; bit-identical), only the
    speed does. ``serial=False`` runs the parallel kernels even on one thread (tests: the
    serial compilation may round differently under fastmath, ~1e-15 relative)."""
    global _threads_override, _serial_for_one
    _threads_override = None if n is None else int(n)
    _serial_for_one = bool(serial)


def _apply_threads() -> dict:
    """The kernel set for this call: serial ones for 1 thread, else the parallel ones with
    numba's per-calling-thread count set (cheap, so it is done on every call)."""
    import numba
    want = _threads_override if _threads_override is not None else default_threads()
    want = max(1, min(want, numba.config.NUMBA_NUM_THREADS))
    if want == 1 and _serial_for_one:
        return _SER
    if numba.get_num_threads() != want:
        numba.set_num_threads(want)
    return _PAR


# ---------------------------------------------------------------- scratch buffers

class _Scratch(threading.local):
    """Per-thread buffers reused across calls (grown, never shrunk), for arrays that do
    not outlive one forward or one backward: projection intermediates, pair gradients.
    Anything returned to the caller or kept in a ForwardState is allocated fresh."""

    def __init__(self):
        self.bufs: dict = {}

    def get(self, name: str, shape: tuple, dtype=np.float64) -> np.ndarray:
        n = int(np.prod(shape))
        b = self.bufs.get(name)
        if b is None or b.size < n or b.dtype != dtype:
            b = np.empty(max(n, 1) + n // 4, dtype)  # 25% headroom against regrowth
            self.bufs[name] = b
        return b[:n].reshape(shape)


_scratch = _Scratch()


class _Lease:
    """Buffers owned by one ForwardState (the backward needs them), recycled through a
    small pool when the state is garbage-collected: fresh multi-MB arrays page-fault on
    first touch (measured: +3 ms per forward at 30k Gaussians for the contribution log
    alone), recycled ones do not."""

    __slots__ = ("bufs",)

    def __init__(self):
        self.bufs = {}

    get = _Scratch.get


_POOL: list = []
_POOL_MAX = 6  # a few renders in flight (e.g. several keyframes per mapping step)
_POOL_LOCK = threading.Lock()


def _lease() -> _Lease:
    with _POOL_LOCK:
        return _POOL.pop() if _POOL else _Lease()


def _unlease(lease: _Lease) -> None:
    with _POOL_LOCK:
        if len(_POOL) < _POOL_MAX:
            _POOL.append(lease)


# ---------------------------------------------------------------- Python drivers

@dataclass
class ForwardState:
    """Everything the backward needs, plus the forward outputs.

    The input arrays are the caller's (float32 or float64, not copied); the kernels read
    them as float64. ``order`` [V] are the visible Gaussians in depth order; ``soa``/``box``
    their projected table (see ``_bin``); ``pairs`` index ranks into it. ``color``,
    ``depth_acc`` and ``opacity`` are in the input dtype; ``T_final`` is float64.
    """

    means: np.ndarray
    quats: np.ndarray
    log_scales: np.ndarray
    logits: np.ndarray
    R_cw: np.ndarray
    t_cw: np.ndarray
    fx: float
    fy: float
    lims: np.ndarray
    width: int
    height: int
    tile: int
    ntx: int
    valid: np.ndarray
    radii: np.ndarray
    order: np.ndarray
    soa: np.ndarray
    box: np.ndarray
    start: np.ndarray
    pairs: np.ndarray
    color: np.ndarray
    depth_acc: np.ndarray
    opacity: np.ndarray
    T_final: np.ndarray
    last: np.ndarray
    tile_jmax: np.ndarray
    n_eval_fwd: int
    log_start: np.ndarray | None = None   # contribution log (record=True), see _composite_fwd
    log_code: np.ndarray | None = None
    log_G: np.ndarray | None = None
    pair_end: np.ndarray | None = None
    planar_depth: bool = False             # depth_acc holds plane depths: not differentiable


def fov_limits(fx, fy, cx, cy, width, height) -> np.ndarray:
    """Clamp limits on x/z, y/z for J: (x_neg, x_pos, y_neg, y_pos), as in raster_torch."""
    pad = FOV_CLAMP - 1.0
    tx, ty = 0.5 * width / fx, 0.5 * height / fy
    return np.array([cx / fx + pad * tx, (width - cx) / fx + pad * tx,
                     cy / fy + pad * ty, (height - cy) / fy + pad * ty])


def _c(a: np.ndarray) -> np.ndarray:
    """C-contiguous float32/float64 view (copies only when needed)."""
    if a.dtype != np.float32 and a.dtype != np.float64:
        a = a.astype(np.float64)
    return np.ascontiguousarray(a)


def forward(means, quats, log_scales, logits, colors, R_cw, t_cw, fx, fy, cx, cy,
            width, height, near, far, tile=16, record=True, planar_depth=False,
            flat_max=0.5, reach=0.2) -> ForwardState:
    """Render. Gaussian inputs are numpy arrays of one dtype, float32 or float64 (means
    [N, 3], quats [N, 4], log_scales [N, 3], logits [N], colors [N, 3]); they are read in
    place (not copied) and all arithmetic is float64. R_cw [3, 3], t_cw [3] world->camera.
    The image outputs come back in the Gaussians' dtype. ``record`` keeps the
    contribution log the fast backward replays (~12 bytes per contribution, a few MB);
    pass False for a forward that will not be differentiated.

    ``planar_depth``: ``depth_acc`` accumulates each flat Gaussian's plane depth at the pixel
    instead of its centre depth (:func:`_plane_slopes`; smallest scale <= ``flat_max`` x the
    middle one; at most 3 x its largest scale + ``reach`` x its depth away from the centre).
    The expected depth of opaque splats on a slanted surface (a floor seen at a grazing angle)
    is biased towards the camera when each splat counts with its centre depth:
    the front splats covering a pixel have the larger weights. With plane depths every splat
    of the surface reports the surface's depth at that pixel. Forward only (no ``record``).
    """
    if planar_depth and record:
        raise ValueError("forward: planar_depth renders are not differentiable; pass record=False")
    if planar_depth and not (flat_max > 0 and reach >= 0 and math.isfinite(flat_max) and math.isfinite(reach)):
        raise ValueError(f"forward: planar depth needs flat_max > 0 and reach >= 0, got {flat_max!r}, {reach!r}")
    kern = _apply_threads()
    means, quats, log_scales, logits, colors = (_c(x) for x in (means, quats, log_scales,
                                                                 logits, colors))
    R_cw = np.ascontiguousarray(R_cw, dtype=np.float64)
    t_cw = np.ascontiguousarray(t_cw, dtype=np.float64)
    dt = means.dtype
    n = means.shape[0]
    lims = fov_limits(fx, fy, cx, cy, width, height)
    proj = _scratch.get("proj", (8, n))
    u, v, z, conA, conB, conC, opac, qmax = proj
    bbox = _scratch.get("bbox", (n, 4), np.int32)
    radii = np.empty(n, np.int32)      # returned to the caller: fresh
    valid = np.empty(n, np.bool_)
    if n:
        kern["project"](means, quats, log_scales, logits, R_cw, t_cw, fx, fy, cx, cy, width, height,
                 near, far, lims, u, v, z, conA, conB, conC, opac, qmax, bbox, radii, valid)
    idx = np.flatnonzero(valid)
    # Stable: equal depths keep index order, as torch.argsort(stable=True) in the reference.
    order = idx[np.argsort(z[idx], kind="stable")].astype(np.int32)
    ntx, nty = -(-width // tile), -(-height // tile)
    ntiles = ntx * nty
    nv = order.shape[0]
    ls = _lease()
    soa = ls.get("soa", (nv, 11))
    box = ls.get("box", (nv, 4), np.int32)
    start = ls.get("start", (ntiles + 1,), np.int64)
    log_start = ls.get("log_start", (ntiles + 1,), np.int64)
    planar = bool(planar_depth and n)
    slope = plane = _NOSLOPE
    if planar:
        slope = _scratch.get("slope", (n, 5))
        kern["plane_slopes"](means, quats, log_scales, R_cw, t_cw, fx, fy, cx, cy, valid, float(flat_max),
                             float(reach), slope)
        plane = ls.get("plane", (nv, 5))
    npairs = int(_bin_gather(order, bbox, u, v, z, conA, conB, conC, opac, qmax, colors,
                             tile, ntx, soa, box, start, log_start, slope, plane, planar))
    pairs = ls.get("pairs", (npairs,), np.int32)
    _bin_fill(box, tile, ntx, start, _scratch.get("fill", (ntiles,), np.int64), pairs)
    record = bool(record) and tile <= 0xFFFF
    if record:
        cap = int(log_start[-1])
        log_code = ls.get("log_code", (cap,), np.int32)
        log_G = ls.get("log_G", (cap,))
        pair_end = ls.get("pair_end", (npairs,), np.int64)
    else:
        log_code, log_G, pair_end = _NOLOG_I, _NOLOG_F, _NOLOG_J
    color = np.empty((height, width, 3), dt)       # returned to the caller: fresh
    depth_acc = np.empty((height, width), dt)
    opacity = np.empty((height, width), dt)
    T_final = ls.get("T_final", (height, width))
    last = ls.get("last", (height, width), np.int32)
    tile_jmax = ls.get("tile_jmax", (ntiles,), np.int64)
    n_eval = _scratch.get("n_eval_f", (ntx * nty,), np.int64)
    kern["composite_fwd"](start, pairs, soa, box, width, height, tile, ntx,
                   color, depth_acc, opacity, T_final, last, tile_jmax, n_eval,
                   record, log_start, log_code, log_G, pair_end, planar, plane)
    st = ForwardState(means, quats, log_scales, logits, R_cw, t_cw, fx, fy, lims,
                      width, height, tile, ntx, valid, radii, order, soa, box, start, pairs,
                      color, depth_acc, opacity, T_final, last, tile_jmax, int(n_eval.sum()))
    if record:
        st.log_start, st.log_code, st.log_G, st.pair_end = log_start, log_code, log_G, pair_end
    st.planar_depth = bool(planar_depth)
    weakref.finalize(st, _unlease, ls)
    return st


_NOLOG_I = np.zeros(1, np.int32)
_NOSLOPE = np.zeros((1, 5))
_NOLOG_F = np.zeros(1)
_NOLOG_J = np.zeros(1, np.int64)


_DUMMY2 = np.zeros((1, 4))
_DUMMY1 = np.zeros(1)


def backward(st: ForwardState, g_color, g_depth_acc, g_opacity, pose_only=False, replay=True):
    """Gradients of a scalar loss given dL/d(color [H, W, 3], depth_acc [H, W], opacity [H, W])
    (numpy, float32 or float64, C-contiguous).

    Returns a dict: means, quats, log_scales, logits, colors (in the Gaussians' dtype; None
    when ``pose_only``), R_cw [3, 3] and t_cw [3] (float64), and n_eval (alpha
    evaluations in the backward). ``pose_only`` skips colour/opacity accumulation and the
    per-Gaussian parameter chain; its R_cw/t_cw gradients equal the full path's.
    ``replay`` uses the forward's contribution log when it has one (the fast path); False
    re-evaluates every contribution (the reference walk, same result to rounding).
    """
    if st.planar_depth:
        raise ValueError("backward: this forward rendered planar depth, which is not differentiable")
    kern = _apply_threads()
    g_color, g_depth_acc, g_opacity = (_c(x) for x in (g_color, g_depth_acc, g_opacity))
    n = st.means.shape[0]
    nv = st.order.shape[0]
    dt = st.means.dtype
    pair_grads = _scratch.get("pair_grads", (st.pairs.shape[0], 10))
    n_eval = _scratch.get("n_eval_b", (st.start.shape[0] - 1,), np.int64)
    n_eval[:] = 0
    # opacity = 1 - T_final is composited as feature 1; background is added outside.
    if replay and st.log_code is not None:
        kern["composite_bwd_log"](st.start, st.pairs, st.soa, st.width, st.height, st.tile, st.ntx,
                           st.T_final, st.last, st.tile_jmax, st.log_start, st.log_code,
                           st.log_G, st.pair_end, g_color, g_depth_acc, g_opacity,
                           pose_only, pair_grads, n_eval)
    else:
        kern["composite_bwd"](st.start, st.pairs, st.soa, st.box, st.width, st.height, st.tile,
                       st.ntx, st.T_final, st.last, st.tile_jmax, g_color, g_depth_acc,
                       g_opacity, pose_only, pair_grads, n_eval)
    g2d = _scratch.get("g2d", (nv, 10))
    _reduce_pairs(st.start, st.pairs, pair_grads, st.tile_jmax, g2d)
    g_pose = _scratch.get("g_pose", (nv, 12))
    if pose_only:
        g_means = g_quats = g_logs = g_colors = _DUMMY2
        g_logits = _DUMMY1
    else:
        g_means = np.zeros((n, 3), dt); g_quats = np.zeros((n, 4), dt)
        g_logs = np.zeros((n, 3), dt); g_logits = np.zeros(n, dt); g_colors = np.zeros((n, 3), dt)
    if nv:
        kern["project_bwd"](st.means, st.quats, st.log_scales, st.logits, st.R_cw, st.t_cw, st.fx,
                     st.fy, st.lims, st.order, g2d, pose_only, g_means, g_quats, g_logs,
                     g_logits, g_colors, g_pose)
        gsum = _sum_rows(g_pose)
    else:
        gsum = np.zeros(12)
    out = dict(R_cw=gsum[:9].reshape(3, 3), t_cw=gsum[9:].copy(), n_eval=int(n_eval.sum()))
    if pose_only:
        out.update(means=None, quats=None, log_scales=None, logits=None, colors=None)
    else:
        out.update(means=g_means, quats=g_quats, log_scales=g_logs, logits=g_logits,
                   colors=g_colors)
    return out
