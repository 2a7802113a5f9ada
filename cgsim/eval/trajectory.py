"""Trajectory metrics: timestamp association, ATE and RPE (evo-compatible, numpy only).

Every function takes plain arrays — timestamps ``[N]`` in seconds and poses ``T_world_cam``
``[N, 4, 4]`` in metres — and never mutates them. The numbers match evo 1.38
(``evo_ape`` / ``evo_rpe`` with ``translation_part`` / ``rotation_angle_rad``); the test
suite cross-checks against evo's Python API when it is installed.

Alignment modes (``align=``), applied to the estimate:

- ``"se3"``: rigid Umeyama alignment of the positions (evo ``-a``).
- ``"sim3"``: similarity Umeyama alignment, scale corrected (evo ``-as``).
- ``"origin"``: ``T_ref[0] @ inv(T_est[0])`` so the first poses coincide, nothing else
  (evo ``--align_origin``; the "raw trajectory" figures of the paper).
- ``"none"``: the estimate as it is.

Units: metres and radians in every result; ``*_cm`` / ``*_deg`` properties for reports.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from cgsim.geometry import rotmat_to_quat, se3_inverse, so3_log, umeyama_alignment

AlignMode = Literal["se3", "sim3", "origin", "none"]
ALIGN_MODES: tuple[str, ...] = ("se3", "sim3", "origin", "none")


class AssociationError(ValueError):
    """No (or too few) timestamps of two trajectories could be matched."""


# ----------------------------------------------------------------------------- checks


def _as_poses(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be poses [N, 4, 4], got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf")
    return T


def _as_stamps(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{name} must be timestamps [N] in seconds, got shape {t.shape}")
    if t.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} contains NaN or inf")
    return t


def _pair(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T_est = _as_poses(T_est, "T_est")
    T_ref = _as_poses(T_ref, "T_ref")
    if len(T_est) != len(T_ref):
        raise ValueError(
            f"T_est and T_ref must be associated pose for pose, got {len(T_est)} and {len(T_ref)} "
            "poses (call associate() first)"
        )
    if len(T_est) == 0:
        raise ValueError("empty trajectories")
    return T_est, T_ref


# ------------------------------------------------------------------------ association


def _nearest_matches(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float, offset_2: float
) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``matching_time_indices``: for each stamp_1 its closest stamp_2 within max_diff.

    Vectorised, but with the same comparisons (<=, tie to the earlier stamp) and the same
    floating-point order (the offset is added to stamps_2) so the indices are identical.
    """
    s1 = stamps_1
    s2 = stamps_2 + offset_2
    if np.all(np.diff(s2) >= 0):
        inside = ~((s1 < s2[0] - max_diff) | (s1 > s2[-1] + max_diff))
        upper = np.minimum(np.searchsorted(s2, s1, side="right"), len(s2) - 1)
        diff_ub = s2[upper] - s1
        diff_lb = np.where(upper > 0, s1 - s2[np.maximum(upper - 1, 0)], np.inf)
        take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
        take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
        ok = inside & (take_ub | take_lb)
        best = np.where(take_ub, upper, upper - 1)
        return np.nonzero(ok)[0], best[ok]
    # Unsorted stamps: brute force, in chunks so memory stays bounded.
    idx_1, idx_2 = [], []
    for start in range(0, len(s1), 1024):
        chunk = s1[start : start + 1024]
        diffs = np.abs(s2[None, :] - chunk[:, None])
        j = np.argmin(diffs, axis=1)
        good = diffs[np.arange(len(chunk)), j] <= max_diff
        idx_1.append(np.nonzero(good)[0] + start)
        idx_2.append(j[good])
    return np.concatenate(idx_1), np.concatenate(idx_2)


def _tum_greedy_matches(
    t_est: np.ndarray, t_ref: np.ndarray, max_dt: float, offset: float
) -> tuple[np.ndarray, np.ndarray]:
    """TUM ``associate.py``: all pairs with |t_ref - (t_est + offset)| < max_dt, taken greedily
    by increasing difference, each stamp used at most once."""
    te = t_est + offset
    order = np.argsort(t_ref, kind="stable")
    tr = t_ref[order]
    lo = np.searchsorted(tr, te - max_dt, side="left")
    hi = np.searchsorted(tr, te + max_dt, side="right")
    counts = hi - lo
    ie = np.repeat(np.arange(len(te)), counts)
    ir_sorted = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if counts.sum() else np.array([], int)
    ir = order[ir_sorted]
    diff = np.abs(te[ie] - t_ref[ir])
    keep = diff < max_dt
    ie, ir, diff = ie[keep], ir[keep], diff[keep]
    used_e = np.zeros(len(te), bool)
    used_r = np.zeros(len(t_ref), bool)
    out_e, out_r = [], []
    for k in np.lexsort((ir, ie, diff)):
        a, b = ie[k], ir[k]
        if not used_e[a] and not used_r[b]:
            used_e[a] = used_r[b] = True
            out_e.append(a)
            out_r.append(b)
    out_e, out_r = np.asarray(out_e, int), np.asarray(out_r, int)
    o = np.argsort(out_e)
    return out_e[o], out_r[o]


def associate(
    t_est: np.ndarray,
    t_ref: np.ndarray,
    max_dt: float = 0.02,
    offset: float = 0.0,
    method: Literal["evo", "tum"] = "evo",
) -> tuple[np.ndarray, np.ndarray]:
    """Match estimate and reference timestamps; returns index arrays ``(idx_est, idx_ref)``.

    t_est [N], t_ref [M]: seconds. ``offset`` (s) is added to the estimate's stamps before
    matching (evo ``--t_offset``, TUM ``--offset``). ``max_dt`` (s) is the largest accepted
    time difference.

    ``method="evo"`` (default) reproduces ``evo.core.sync.associate_trajectories`` with
    ``SyncMethod.nearest_time``: starting from the trajectory with fewer poses (the estimate on
    a tie), each of its stamps takes its nearest stamp in the other within ``max_dt``
    (inclusive). A long-side stamp can then be matched twice. ``method="tum"`` is TUM's
    ``associate.py``: greedy by increasing difference, strict ``< max_dt``, one-to-one.

    The output is ordered by increasing ``idx_est`` for ``"tum"`` and by increasing index of
    the shorter trajectory for ``"evo"`` (which is ``idx_est``-ascending for sorted stamps).
    Raises :class:`AssociationError` when nothing matches.
    """
    t_est = _as_stamps(t_est, "t_est")
    t_ref = _as_stamps(t_ref, "t_ref")
    if not max_dt >= 0:
        raise ValueError(f"max_dt must be >= 0 seconds, got {max_dt}")
    if method == "evo":
        # evo is called as associate_trajectories(traj_ref, traj_est, offset_2=offset).
        if len(t_est) > len(t_ref):
            i_ref, i_est = _nearest_matches(t_ref, t_est, max_dt, offset)
        else:
            i_est, i_ref = _nearest_matches(t_est, t_ref, max_dt, -offset)
    elif method == "tum":
        i_est, i_ref = _tum_greedy_matches(t_est, t_ref, max_dt, offset)
    else:
        raise ValueError(f"method must be 'evo' or 'tum', got {method!r}")
    if len(i_est) == 0:
        raise AssociationError(
            f"no matching timestamps within max_dt={max_dt} s (offset {offset} s); estimate spans "
            f"[{t_est.min():.3f}, {t_est.max():.3f}] s, reference [{t_ref.min():.3f}, {t_ref.max():.3f}] s"
        )
    return np.asarray(i_est, dtype=np.int64), np.asarray(i_ref, dtype=np.int64)


# -------------------------------------------------------------------------- alignment


def alignment_transform(
    T_est: np.ndarray, T_ref: np.ndarray, align: AlignMode = "se3", n_align: int | None = None
) -> tuple[np.ndarray, float]:
    """The transform that :func:`align_trajectory` applies; returns ``(S_align [4, 4], scale)``.

    ``S_align`` maps estimate-world positions into the reference world,
    ``p_ref ~= S_align[:3, :3] @ p_est + S_align[:3, 3]``, with ``S_align[:3, :3] = scale * R``.
    ``n_align``: use only the first n poses to estimate it (evo ``--n_to_align``); None = all.
    """
    T_est, T_ref = _pair(T_est, T_ref)
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {ALIGN_MODES}, got {align!r}")
    if align == "none":
        return np.eye(4), 1.0
    if align == "origin":
        return T_ref[0] @ se3_inverse(T_est[0]), 1.0
    n = len(T_est) if n_align is None else int(n_align)
    if n_align is None and n < 3:
        raise ValueError(f"{align} alignment needs at least 3 associated poses, got {n}")
    if not 3 <= n <= len(T_est):
        raise ValueError(f"n_align must be in [3, {len(T_est)}] for {align} alignment, got {n}")
    S = umeyama_alignment(T_est[:n, :3, 3], T_ref[:n, :3, 3], with_scale=(align == "sim3"))
    scale = float(np.cbrt(np.linalg.det(S[:3, :3]))) if align == "sim3" else 1.0
    return S, scale


def apply_alignment(T_est: np.ndarray, S_align: np.ndarray) -> np.ndarray:
    """Apply a similarity ``S_align`` [4, 4] to poses [N, 4, 4]; returns new rigid poses.

    As in evo, the scale acts on positions only: ``R' = R_a R``, ``t' = s R_a t + t_a``,
    so the outputs stay valid SE(3) poses (RPE and rotation errors remain meaningful).
    """
    T = _as_poses(T_est, "T_est")
    S = np.asarray(S_align, dtype=np.float64)
    # the scale as a column's norm, not cbrt(det): a Sim(3) fit onto a reference that hardly moves
    # has s ~ 1e-110, whose cube underflows to 0 (R_a would be 0/0)
    s = float(np.linalg.norm(S[:3, 0]))
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"apply_alignment: the similarity has no positive finite scale (got {s!r})")
    R_a = S[:3, :3] / s
    out = np.empty_like(T)
    out[:, :3, :3] = R_a @ T[:, :3, :3]
    out[:, :3, 3] = T[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    out[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out


def align_trajectory(
    T_est: np.ndarray, T_ref: np.ndarray, align: AlignMode = "se3", n_align: int | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """Align an associated estimate onto the reference without touching either input.

    T_est, T_ref: [N, 4, 4] ``T_world_cam``, pose i of one matched to pose i of the other.
    Returns ``(T_est_aligned [N, 4, 4], S_align [4, 4], scale)``; see the module docstring for
    the modes and :func:`alignment_transform` for ``S_align``.
    """
    S, scale = alignment_transform(T_est, T_ref, align, n_align)
    return apply_alignment(T_est, S), S, scale


# ------------------------------------------------------------------------------- ATE


@dataclass(frozen=True, slots=True)
class AteResult:
    """Absolute trajectory error (translation part) after alignment. Metres.

    Statistics follow evo: ``std`` is the population standard deviation.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    errors: np.ndarray  # [N] metres, per associated pose
    T_align: np.ndarray  # [4, 4] similarity applied to the estimate (scale inside the 3x3 block)
    scale: float  # 1.0 unless align="sim3"
    align: str
    T_est_aligned: np.ndarray  # [N, 4, 4]

    @property
    def num_poses(self) -> int:
        return int(self.errors.size)

    @property
    def rmse_cm(self) -> float:
        return 100.0 * self.rmse

    def summary(self) -> str:
        """One line for reports, in centimetres."""
        extra = f", scale {self.scale:.4f}" if self.align == "sim3" else ""
        return (
            f"ATE-RMSE {100 * self.rmse:.3f} cm (align {self.align}, N={self.num_poses}{extra}; "
            f"mean {100 * self.mean:.3f}, median {100 * self.median:.3f}, max {100 * self.max:.3f} cm)"
        )


def _stats(e: np.ndarray) -> dict[str, float]:
    return dict(
        rmse=float(np.sqrt(np.mean(e**2))),
        mean=float(np.mean(e)),
        median=float(np.median(e)),
        std=float(np.std(e)),
        min=float(np.min(e)),
        max=float(np.max(e)),
        sse=float(np.sum(e**2)),
    )


def ate(
    T_est: np.ndarray, T_ref: np.ndarray, align: AlignMode = "se3", n_align: int | None = None
) -> AteResult:
    """Absolute trajectory error of associated poses, translation part (evo ``evo_ape -r trans_part``).

    T_est, T_ref: [N, 4, 4] ``T_world_cam`` in metres, already associated (see
    :func:`associate`). Error i is ``|| t_est_aligned[i] - t_ref[i] ||`` in metres.
    """
    T_al, S, scale = align_trajectory(T_est, T_ref, align, n_align)
    T_ref = np.asarray(T_ref, dtype=np.float64)
    errors = np.linalg.norm(T_al[:, :3, 3] - T_ref[:, :3, 3], axis=1)
    return AteResult(**_stats(errors), errors=errors, T_align=S, scale=scale, align=align, T_est_aligned=T_al)


def evaluate_ate(
    t_est: np.ndarray,
    T_est: np.ndarray,
    t_ref: np.ndarray,
    T_ref: np.ndarray,
    *,
    max_dt: float = 0.02,
    offset: float = 0.0,
    align: AlignMode = "se3",
) -> AteResult:
    """:func:`associate` then :func:`ate` in one call (timestamps in s, poses [N, 4, 4] in m)."""
    T_est = _as_poses(T_est, "T_est")
    T_ref = _as_poses(T_ref, "T_ref")
    if len(t_est) != len(T_est) or len(t_ref) != len(T_ref):
        raise ValueError("each timestamp array must have one entry per pose")
    i_est, i_ref = associate(t_est, t_ref, max_dt=max_dt, offset=offset)
    return ate(T_est[i_est], T_ref[i_ref], align=align)


# ------------------------------------------------------------------------------- RPE


@dataclass(frozen=True, slots=True)
class RpeResult:
    """Relative pose error over pose pairs (i, j). Translation in metres, rotation in radians.

    For pair (i, j): ``E = inv(inv(Q_i) Q_j) @ inv(P_i) P_j`` with Q the reference and P the
    estimate (TUM RGB-D / evo); trans error ``||t(E)||``, rot error ``angle(R(E))``.
    """

    trans_errors: np.ndarray  # [M] metres
    rot_errors: np.ndarray  # [M] radians
    pairs: np.ndarray  # [M, 2] indices into the associated trajectories
    delta: float
    delta_unit: str

    def _t(self) -> dict[str, float]:
        return _stats(self.trans_errors)

    def _r(self) -> dict[str, float]:
        return _stats(self.rot_errors)

    @property
    def num_pairs(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def trans_rmse(self) -> float:
        return self._t()["rmse"]

    @property
    def trans_mean(self) -> float:
        return self._t()["mean"]

    @property
    def trans_median(self) -> float:
        return self._t()["median"]

    @property
    def trans_std(self) -> float:
        return self._t()["std"]

    @property
    def trans_max(self) -> float:
        return self._t()["max"]

    @property
    def rot_rmse(self) -> float:
        return self._r()["rmse"]

    @property
    def rot_mean(self) -> float:
        return self._r()["mean"]

    @property
    def rot_median(self) -> float:
        return self._r()["median"]

    @property
    def rot_max(self) -> float:
        return self._r()["max"]

    @property
    def rot_rmse_deg(self) -> float:
        return float(np.degrees(self.rot_rmse))

    @property
    def rot_mean_deg(self) -> float:
        return float(np.degrees(self.rot_mean))

    @property
    def rot_max_deg(self) -> float:
        return float(np.degrees(self.rot_max))

    @property
    def trans_rmse_cm(self) -> float:
        return 100.0 * self.trans_rmse

    def summary(self) -> str:
        return (
            f"RPE (delta {self.delta:g} {self.delta_unit}, {self.num_pairs} pairs): "
            f"trans RMSE {100 * self.trans_rmse:.3f} cm, rot RMSE {self.rot_rmse_deg:.3f} deg"
        )


def rpe_pairs(
    T: np.ndarray,
    delta: float = 1,
    delta_unit: Literal["frames", "m", "s"] = "frames",
    t: np.ndarray | None = None,
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
) -> np.ndarray:
    """Index pairs (i, j) [M, 2] that are ``delta`` apart along trajectory ``T`` [N, 4, 4].

    ``"frames"``: j = i + delta. ``"m"``: travelled path length (evo's ``filter_pairs_by_path``).
    ``"s"``: elapsed time from timestamps ``t`` [N] (seconds; evo has no time unit — this uses
    the same rules as the path mode with time in place of distance). Without ``all_pairs`` the
    pairs are consecutive and non-overlapping (evo's default); with it, every start i gets the
    j whose distance is closest to delta, kept if within ``delta * rel_delta_tol``.
    """
    T = _as_poses(T, "T")
    n = len(T)
    if delta_unit == "frames":
        if delta < 1 or float(delta) != int(delta):
            raise ValueError(f"delta must be a positive integer number of frames, got {delta}")
        d = int(delta)
        starts = np.arange(0, n, 1 if all_pairs else d)
        starts = starts[starts + d < n]
        pairs = np.stack([starts, starts + d], axis=1) if len(starts) else np.zeros((0, 2), int)
    elif delta_unit in ("m", "s"):
        if not delta > 0:
            raise ValueError(f"delta must be > 0 {delta_unit}, got {delta}")
        if delta_unit == "m":
            steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
            acc = np.concatenate([[0.0], np.cumsum(steps)])
        else:
            if t is None:
                raise ValueError("delta_unit='s' needs the timestamps t [N]")
            acc = _as_stamps(t, "t")
            if len(acc) != n:
                raise ValueError(f"t has {len(acc)} stamps for {n} poses")
            if np.any(np.diff(acc) < 0):
                raise ValueError("delta_unit='s' needs non-decreasing timestamps t")
        if all_pairs:
            tol = delta * rel_delta_tol
            out = []
            for i in range(n - 1):
                dist = acc[i + 1 :] - acc[i]
                k = int(np.argmin(np.abs(dist - delta)))
                if abs(dist[k] - delta) <= tol:
                    out.append((i, i + 1 + k))
            pairs = np.asarray(out, int).reshape(-1, 2)
        else:
            ids, cur = [0], 0.0
            for i in range(1, n):
                if delta_unit == "m":
                    # Accumulated step by step, exactly as evo does.
                    cur += float(steps[i - 1])
                    reached = cur >= delta
                else:
                    # Elapsed time from the pair's start; the 1e-9 relative slack keeps
                    # stamps like k / 30 s from missing an exact delta by rounding.
                    reached = acc[i] - acc[ids[-1]] >= delta * (1.0 - 1e-9)
                if reached:
                    ids.append(i)
                    cur = 0.0
            pairs = np.stack([ids[:-1], ids[1:]], axis=1) if len(ids) > 1 else np.zeros((0, 2), int)
    else:
        raise ValueError(f"delta_unit must be 'frames', 'm' or 's', got {delta_unit!r}")
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} {delta_unit} gives no pose pairs on {n} poses")
    return pairs.astype(np.int64)


def rpe(
    T_est: np.ndarray,
    T_ref: np.ndarray,
    delta: float = 1,
    delta_unit: Literal["frames", "m", "s"] = "frames",
    t: np.ndarray | None = None,
    all_pairs: bool = False,
    rel_delta_tol: float = 0.1,
    pairs_from_reference: bool = False,
) -> RpeResult:
    """Relative pose error of associated poses [N, 4, 4] (evo ``evo_rpe``).

    Pairs come from the estimate (evo's default) or, with ``pairs_from_reference``, from the
    reference; see :func:`rpe_pairs` for ``delta`` / ``delta_unit`` / ``t``. RPE needs no
    alignment (it is invariant to a rigid change of world frame); for a scale-drifting
    monocular estimate, align with ``"sim3"`` first (:func:`align_trajectory`).
    """
    T_est, T_ref = _pair(T_est, T_ref)
    pairs = rpe_pairs(T_ref if pairs_from_reference else T_est, delta, delta_unit, t, all_pairs, rel_delta_tol)
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = se3_inverse(T_ref[i]) @ T_ref[j]
    P_rel = se3_inverse(T_est[i]) @ T_est[j]
    E = se3_inverse(Q_rel) @ P_rel
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.linalg.norm(so3_log(E[:, :3, :3]), axis=1)
    return RpeResult(trans_errors=trans, rot_errors=rot, pairs=pairs, delta=float(delta), delta_unit=delta_unit)


# ------------------------------------------------------------------------------- error breakdown


def _unit_up(up, who: str) -> np.ndarray:
    """``up`` as a unit 3-vector; ValueError naming ``who`` for anything else."""
    up = np.asarray(up, dtype=np.float64).reshape(-1)
    if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
        raise ValueError(f"{who}: up must be a finite non-zero 3-vector, got {up!r}")
    return up / np.linalg.norm(up)


@dataclass(frozen=True, slots=True)
class AteBreakdown:
    """Where an aligned trajectory's position error lies. Metres (RMSE over the poses).

    ``along``: along the reference's horizontal direction of travel at that pose; ``vertical``: along
    ``up``; ``lateral``: the rest (horizontal, across the direction of travel).
    ``local_scale``: for consecutive windows of ``window`` steps (``window`` + 1 poses, the
    windows sharing their end poses; a last partial window is dropped), the estimated over the
    reference path length inside the window (unaligned, so a map that shrinks shows < 1 in
    every window while a global Sim(3) scale only shows the mean); windows where the
    reference moves less than ``min_path_m`` are skipped.
    """

    align: str
    along: float
    lateral: float
    vertical: float
    local_scale: np.ndarray  # [W]
    window: int

    def to_dict(self) -> dict:
        ls = self.local_scale
        q = (lambda f: float(f(ls)) if ls.size else float("nan"))
        return {"align": self.align, "along_m": self.along, "lateral_m": self.lateral,
                "vertical_m": self.vertical, "window_steps": self.window,
                "local_scale_min": q(np.min), "local_scale_median": q(np.median),
                "local_scale_max": q(np.max)}


def ate_breakdown(T_est: np.ndarray, T_ref: np.ndarray, align: AlignMode = "sim3",
                  up=(0.0, 0.0, 1.0), window: int = 10, min_path_m: float = 0.05) -> AteBreakdown:
    """Split the ATE into along-track / lateral / vertical parts and measure the local scale.

    T_est, T_ref: associated [N, 4, 4] ``T_world_cam`` (as :func:`ate`); ``up``: the reference
    world's up axis (cgsim's simulated worlds are z-up; pass the gravity-up direction of other
    datasets). The direction of travel at pose i is the central difference of the reference
    positions over +-2 poses; where the reference barely moves (< 1 mm over that span) the
    error counts as lateral/vertical only. ``window`` steps per local-scale window (10 = 1 s at
    10 Hz); windows whose reference path is shorter than ``min_path_m`` are skipped. The poses
    are taken as consecutive: with gaps (a ``valid`` mask) the tangent and the windows run
    across them. The three RMSEs add up in quadrature to ``ate(..., align).rmse``.
    """
    up = _unit_up(up, "ate_breakdown")
    if int(window) < 1:
        raise ValueError(f"ate_breakdown: window must be >= 1 step, got {window!r}")
    T_al, _, _ = align_trajectory(T_est, T_ref, align)
    T_ref = np.asarray(T_ref, dtype=np.float64)
    p_ref = T_ref[:, :3, 3]
    err = T_al[:, :3, 3] - p_ref
    n = len(p_ref)
    k = 2
    lo, hi = np.maximum(np.arange(n) - k, 0), np.minimum(np.arange(n) + k, n - 1)
    tang = p_ref[hi] - p_ref[lo]
    tang = tang - np.outer(tang @ up, up)               # horizontal direction of travel
    tn = np.linalg.norm(tang, axis=1)
    moving = tn > 1e-3
    tang[moving] /= tn[moving, None]
    tang[~moving] = 0.0
    e_vert = err @ up
    e_along = np.einsum("ij,ij->i", err, tang)
    e_lat2 = np.maximum(np.sum(err ** 2, axis=1) - e_vert ** 2 - e_along ** 2, 0.0)
    rms = (lambda x: float(np.sqrt(np.mean(x))))
    p_est = np.asarray(T_est, dtype=np.float64)[:, :3, 3]
    scales = []
    w = int(window)
    for a in range(0, n - w, w):
        lr = np.linalg.norm(np.diff(p_ref[a:a + w + 1], axis=0), axis=1).sum()
        le = np.linalg.norm(np.diff(p_est[a:a + w + 1], axis=0), axis=1).sum()
        if lr >= min_path_m:
            scales.append(le / lr)
    return AteBreakdown(align=align, along=rms(e_along ** 2), lateral=rms(e_lat2), vertical=rms(e_vert ** 2),
                        local_scale=np.asarray(scales), window=w)


@dataclass(frozen=True)
class RotationBreakdown:
    """Where an aligned trajectory's orientation error lies. Degrees over the poses.

    ``tilt``: the angle between the estimated and the reference "up" seen from the camera
    (roll and pitch against gravity: what an accelerometer observes); ``heading``: the rest, the
    rotation about ``up`` (yaw: what it cannot observe). A rotation error about a horizontal axis
    is all tilt, one about ``up`` all heading.
    """

    align: str
    tilt_rmse: float
    tilt_max: float
    heading_rmse: float
    heading_max: float

    def to_dict(self) -> dict:
        return {"align": self.align, "tilt_rmse_deg": self.tilt_rmse, "tilt_max_deg": self.tilt_max,
                "heading_rmse_deg": self.heading_rmse, "heading_max_deg": self.heading_max}


def rotation_breakdown(T_est: np.ndarray, T_ref: np.ndarray, align: AlignMode = "se3",
                       up=(0.0, 0.0, 1.0)) -> RotationBreakdown:
    """Split the orientation error after alignment into tilt (against ``up``) and heading.

    T_est, T_ref: associated [N, 4, 4] ``T_world_cam`` (as :func:`ate`); ``up``: the reference
    world's up axis (cgsim's worlds are z-up). The error rotation of pose i, dR = R_est R_ref^T
    in the reference world, is split swing-twist about ``up``: the twist angle is the heading
    error, and the swing angle (that of dR up against up) the tilt error.
    """
    up = _unit_up(up, "rotation_breakdown")
    T_al, _, _ = align_trajectory(T_est, T_ref, align)
    R_ref = np.asarray(T_ref, dtype=np.float64)[:, :3, :3]
    dR = T_al[:, :3, :3] @ np.transpose(R_ref, (0, 2, 1))
    v = dR @ up
    # atan2(|v x up|, v . up), not arccos(v . up): arccos loses half the digits near 0 (a
    # 1e-16 rounding in the dot product reads as 1e-6 deg of tilt)
    tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(v, up), axis=-1), v @ up))
    q = rotmat_to_quat(dR)  # (w, x, y, z)
    twist = 2.0 * np.arctan2(q[:, 1:] @ up, q[:, 0])
    heading = np.degrees(np.abs((twist + np.pi) % (2.0 * np.pi) - np.pi))
    rms = (lambda x: float(np.sqrt(np.mean(x * x))))
    return RotationBreakdown(align=align, tilt_rmse=rms(tilt), tilt_max=float(tilt.max()),
                             heading_rmse=rms(heading), heading_max=float(heading.max()))


def trajectory_diagnostics(T_est: np.ndarray, T_ref: np.ndarray, up=(0.0, 0.0, 1.0)) -> dict:
    """The error breakdowns a run's metrics carry, as dicts: ``ate_breakdown_sim3`` (where the
    Sim(3) residual lies, the scale per 10 poses) and ``rotation_breakdown_origin`` (tilt and
    heading drift from the first pose: after an SE(3) fit, a straight walk's fitted roll/pitch
    would dominate the tilt, 2.1 vs 0.7 deg RMS on hall fast-straight). Diagnostics must not
    cost a run its other numbers: a failing one gives ``{"error": message}``."""
    out = {}
    for key, fn in (("ate_breakdown_sim3", lambda: ate_breakdown(T_est, T_ref, align="sim3", up=up)),
                    ("rotation_breakdown_origin", lambda: rotation_breakdown(T_est, T_ref, align="origin", up=up))):
        try:
            out[key] = fn().to_dict()
        except Exception as e:
            out[key] = {"error": str(e)}
    return out


__all__ = [
    "ALIGN_MODES",
    "AssociationError",
    "AteBreakdown",
    "RotationBreakdown",
    "AteResult",
    "RpeResult",
    "align_trajectory",
    "alignment_transform",
    "apply_alignment",
    "associate",
    "ate",
    "ate_breakdown",
    "evaluate_ate",
    "rotation_breakdown",
    "rpe",
    "trajectory_diagnostics",
    "rpe_pairs",
]
