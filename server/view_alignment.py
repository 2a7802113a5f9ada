"""View-alignment models: camera poses of a handful of images in one common (temporary) frame.

    aligner = make_view_aligner("geometric")
    va = aligner.estimate(images, intrinsics, depths)   # va.T_world_cam [M, 4, 4]

``T_world_cam`` maps each camera (OpenCV) into the aligner's own "view world" frame, known up
to a similarity (``metric`` says whether the scale is metric). Views that could not be placed
have ``valid[m] = False`` and an identity pose.

Implementations (registered by name):
- ``geometric`` (default, no weights): SIFT matches between all view pairs, essential-matrix
  RANSAC per pair, then incremental registration into the frame of the best-connected view:
  with metric depth, 3D points lifted from a registered view's depth + PnP RANSAC (pycolmap
  LO-RANSAC with non-linear refinement) for the next view; without depth the first pair is
  initialised from the essential matrix and triangulated, and the rest registered by PnP on
  the triangulated points (scale arbitrary).
- ``vggt``: facebookresearch/vggt from a local checkpoint (never downloaded).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from cgsim.geometry import se3_inverse
from cgsim.types import CameraIntrinsics

from .candidates import backproject, essential_inliers, extract_features, match_features, normalized


class ViewAlignerUnavailable(RuntimeError):
    """A view aligner cannot run: missing package or weight file (the message says which)."""


@dataclass(frozen=True, slots=True)
class ViewAlignment:
    """Poses of M views in the aligner's frame.

    T_world_cam [M, 4, 4] camera -> view world (identity where not valid); confidence in
    [0, 1]; valid [M] bool; n_inliers [M] int (per-view support, -1 when not applicable);
    metric: True when the translation is in metres (depth-aided), False if up to scale.
    """

    T_world_cam: np.ndarray
    confidence: float
    valid: np.ndarray
    n_inliers: np.ndarray
    metric: bool
    aligner: str


@runtime_checkable
class ViewAligner(Protocol):
    name: str

    def estimate(self, images: list[np.ndarray], intrinsics: list[CameraIntrinsics],
                 depths: list[np.ndarray | None] | None = None) -> ViewAlignment:
        """images: M RGB uint8 [H, W, 3]; intrinsics: M cameras; depths: M metric z-depth
        maps [H, W] (0 = unknown) or None entries, or None."""
        ...


_REGISTRY: dict[str, Callable[..., ViewAligner]] = {}


def register_view_aligner(name: str):
    """Class decorator: register a ViewAligner factory under ``name``."""
    def deco(cls):
        _REGISTRY[name] = cls
        return cls
    return deco


def available_view_aligners() -> list[str]:
    return sorted(_REGISTRY)


def make_view_aligner(name: str = "geometric", **options) -> ViewAligner:
    """Instantiate a registered aligner; unknown name -> ValueError listing the known ones."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown view aligner {name!r}; registered: {available_view_aligners()}")
    check_view_aligner_options(name, options)
    return _REGISTRY[name](**options)


def check_view_aligner_options(name: str, options: dict) -> None:
    """ValueError naming the options ``name``'s constructor does not take (a mission is checked
    when it is read, not when the server's merge first builds the aligner)."""
    import inspect

    cls = _REGISTRY[name]
    try:
        inspect.signature(cls).bind(**options)
    except TypeError as exc:
        raise ValueError(f"view aligner {name!r}: bad options {sorted(options)} ({exc}); it takes "
                         f"{', '.join(p for p in inspect.signature(cls).parameters)}") from None


def _check_inputs(images, intrinsics, depths):
    if len(images) < 2:
        raise ValueError(f"ViewAligner.estimate needs at least 2 images, got {len(images)}")
    if len(intrinsics) != len(images):
        raise ValueError(f"ViewAligner.estimate: {len(images)} images but {len(intrinsics)} intrinsics")
    if depths is not None and len(depths) != len(images):
        raise ValueError(f"ViewAligner.estimate: {len(images)} images but {len(depths)} depths")
    for m, (img, intr) in enumerate(zip(images, intrinsics)):
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"ViewAligner.estimate: images[{m}] must be uint8 [H, W, 3], got {img.dtype} {img.shape}")
        if (img.shape[1], img.shape[0]) != (intr.width, intr.height):
            raise ValueError(f"ViewAligner.estimate: images[{m}] is {img.shape[1]}x{img.shape[0]} "
                             f"but intrinsics[{m}] say {intr.width}x{intr.height}")
    return [None] * len(images) if depths is None else list(depths)


# ----------------------------------------------------------------------------- geometric

@register_view_aligner("geometric")
class GeometricViewAligner:
    """Feature-based multi-view registration (see module docstring). No weights needed.

    feature/max_features/ratio: local features; pair_px: essential RANSAC threshold (px);
    pnp_px: PnP RANSAC reprojection threshold (px); min_pair_inliers: epipolar inliers for a
    view pair to count; min_pnp_inliers: PnP inliers for a view to be registered.
    """

    name = "geometric"

    def __init__(self, feature: str = "sift", max_features: int = 2000, ratio: float = 0.8,
                 pair_px: float = 2.0, pnp_px: float = 3.0, min_pair_inliers: int = 12,
                 min_pnp_inliers: int = 12, seed: int = 0, min_width: int = 0) -> None:
        self.feature, self.max_features, self.ratio = feature, max_features, ratio
        self.min_width = min_width
        self.pair_px, self.pnp_px = pair_px, pnp_px
        self.min_pair_inliers, self.min_pnp_inliers, self.seed = min_pair_inliers, min_pnp_inliers, seed

    def estimate(self, images, intrinsics, depths=None) -> ViewAlignment:
        import cv2

        depths = _check_inputs(images, intrinsics, depths)
        M = len(images)
        feats = [extract_features(np.asarray(im), self.feature, self.max_features, self.min_width)
                 for im in images]
        pair: dict[tuple[int, int], np.ndarray] = {}
        support = np.zeros(M)
        for a in range(M):
            for b in range(a + 1, M):
                m = match_features(feats[a], feats[b], self.ratio)
                if len(m) < self.min_pair_inliers:
                    continue
                inl, _ = essential_inliers(feats[a].keypoints[m[:, 0]], feats[b].keypoints[m[:, 1]],
                                           intrinsics[a], intrinsics[b], self.pair_px, self.seed)
                if inl.sum() >= self.min_pair_inliers:
                    pair[(a, b)] = m[inl]
                    pair[(b, a)] = m[inl][:, ::-1]
                    support[a] += inl.sum()
                    support[b] += inl.sum()

        T = np.tile(np.eye(4), (M, 1, 1))
        valid = np.zeros(M, dtype=bool)
        n_inl = np.full(M, -1, dtype=np.int64)
        # World points per view: [N_kp, 3] with a validity mask (from depth or triangulation).
        pts = [np.zeros((len(f.keypoints), 3)) for f in feats]
        has = [np.zeros(len(f.keypoints), dtype=bool) for f in feats]
        root = int(np.argmax(support))
        valid[root] = True
        metric = depths[root] is not None

        def lift(v):
            if depths[v] is None:
                return
            X, ok = backproject(feats[v].keypoints, np.asarray(depths[v]), intrinsics[v])
            Xw = X @ T[v, :3, :3].T + T[v, :3, 3]
            new = ok & ~has[v]
            pts[v][new], has[v][new] = Xw[new], True

        def triangulate(v):
            # Triangulate v's matches with registered views where v has no point yet.
            Pv = se3_inverse(T[v])[:3]
            for r in np.nonzero(valid)[0]:
                if r == v or (v, r) not in pair:
                    continue
                m = pair[(v, r)]
                m = m[~has[v][m[:, 0]]]
                if len(m) == 0:
                    continue
                Pr = se3_inverse(T[r])[:3]
                xv = normalized(feats[v].keypoints[m[:, 0]], intrinsics[v])
                xr = normalized(feats[r].keypoints[m[:, 1]], intrinsics[r])
                Xh = cv2.triangulatePoints(Pv, Pr, xv.T, xr.T)
                X = (Xh[:3] / np.where(np.abs(Xh[3]) < 1e-12, 1e-12, Xh[3])).T
                ok = np.ones(len(m), dtype=bool)
                for P, x, f in ((Pv, xv, intrinsics[v].fx), (Pr, xr, intrinsics[r].fx)):
                    Xc = X @ P[:, :3].T + P[:, 3]
                    ok &= Xc[:, 2] > 1e-6
                    proj = Xc[:, :2] / np.where(Xc[:, 2:] > 1e-6, Xc[:, 2:], 1.0)
                    ok &= np.linalg.norm(proj - x, axis=1) * f < 2.0 * self.pnp_px
                pts[v][m[ok, 0]], has[v][m[ok, 0]] = X[ok], True
                if not has[r][m[ok, 1]].all():
                    sel = ok & ~has[r][m[:, 1]]
                    pts[r][m[sel, 1]], has[r][m[sel, 1]] = X[sel], True

        if metric:
            lift(root)
        else:
            # Up-to-scale initialisation from the best partner's essential matrix.
            # Prefer a wide baseline: the essential matrix of a nearby view on a near-planar
            # scene is ill-conditioned, so rank partners by inliers x median image motion.
            def wide(b):
                m = pair[(root, b)]
                flow = np.linalg.norm(feats[root].keypoints[m[:, 0]] - feats[b].keypoints[m[:, 1]], axis=1)
                return len(m) * min(float(np.median(flow)), 40.0)

            partners = [(wide(b), b) for b in range(M)
                        if (root, b) in pair and len(pair[(root, b)]) >= 2 * self.min_pnp_inliers]
            if partners:
                _, b = max(partners)
                m = pair[(root, b)]
                xa = normalized(feats[root].keypoints[m[:, 0]], intrinsics[root])
                xb = normalized(feats[b].keypoints[m[:, 1]], intrinsics[b])
                try:
                    E, _ = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                                threshold=self.pair_px / intrinsics[root].fx)
                except cv2.error:  # degenerate (no motion)
                    E = None
                if E is not None:
                    n_ok, R, t, _ = cv2.recoverPose(E[:3], xa, xb, np.eye(3))
                    if n_ok >= self.min_pnp_inliers:
                        T_b_root = np.eye(4)
                        T_b_root[:3, :3], T_b_root[:3, 3] = R, t.ravel()
                        T[b] = se3_inverse(T_b_root)
                        valid[b], n_inl[b] = True, int(n_ok)
                        triangulate(b)
                        lift(b)

        failed = np.zeros(M, dtype=bool)
        while True:
            best_v, best_corr = -1, None
            for v in range(M):
                if valid[v] or failed[v]:
                    continue
                uv, X, seen = [], [], set()
                for r in np.nonzero(valid)[0]:
                    if (r, v) not in pair:
                        continue
                    for kr, kv in pair[(r, v)]:
                        if has[r][kr] and kv not in seen:
                            seen.add(kv)
                            uv.append(feats[v].keypoints[kv])
                            X.append(pts[r][kr])
                if best_corr is None or len(uv) > len(best_corr[0]):
                    best_v, best_corr = v, (uv, X)
            if best_v < 0 or len(best_corr[0]) < self.min_pnp_inliers:
                break
            v = best_v
            res = _pnp(np.asarray(best_corr[0]), np.asarray(best_corr[1]), intrinsics[v], self.pnp_px)
            if res is None or res[1] < self.min_pnp_inliers:
                failed[v] = True
                continue
            T[v], n_inl[v], valid[v] = se3_inverse(res[0]), res[1], True
            lift(v)
            triangulate(v)

        if valid.sum() < 2:
            conf = 0.0
        else:
            med = float(np.median(n_inl[valid & (n_inl >= 0)])) if (valid & (n_inl >= 0)).any() else 0.0
            conf = float(valid.mean() * min(1.0, med / 100.0))
        n_inl[root] = int(has[root].sum())
        T[~valid] = np.eye(4)
        return ViewAlignment(T, conf, valid, n_inl, metric, self.name)


def _pnp(uv: np.ndarray, X: np.ndarray, intr: CameraIntrinsics, px: float):
    """Robust absolute pose -> (T_cam_world [4, 4], n_inliers) or None (pycolmap, cv2 fallback)."""
    try:
        import pycolmap
    except ImportError:  # pragma: no cover - pycolmap is a dependency; keep a working fallback
        pycolmap = None
    if pycolmap is not None:
        cam = pycolmap.Camera(model="PINHOLE", width=intr.width, height=intr.height,
                              params=[intr.fx, intr.fy, intr.cx, intr.cy])
        opt = pycolmap.AbsolutePoseEstimationOptions()
        opt.ransac.max_error = px
        opt.ransac.random_seed = 0
        r = pycolmap.estimate_and_refine_absolute_pose(uv.astype(np.float64), X.astype(np.float64), cam, opt)
        if r is None:
            return None
        T = np.eye(4)
        T[:3] = r["cam_from_world"].matrix()
        return T, int(r["num_inliers"])
    import cv2

    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, intr.K, None, reprojectionError=px, iterationsCount=500)
    if not ok or inl is None:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return T, len(inl)


# ----------------------------------------------------------------------------- VGGT

def vggt_extrinsics_to_T_world_cam(extrinsics: np.ndarray) -> np.ndarray:
    """VGGT extrinsics [S, 3, 4] (world -> camera, OpenCV, first camera = identity) ->
    our ``T_world_cam`` [S, 4, 4] (camera -> VGGT world)."""
    E = np.asarray(extrinsics, dtype=np.float64)
    if E.ndim != 3 or E.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"VGGT extrinsics must be [S, 3, 4], got {E.shape}")
    T_cam_world = np.tile(np.eye(4), (E.shape[0], 1, 1))
    T_cam_world[:, :3, :] = E[:, :3, :]
    return se3_inverse(T_cam_world)


@register_view_aligner("vggt")
class VggtViewAligner:
    """facebookresearch/vggt (``pip install vggt`` or the repo) from a local checkpoint.

    checkpoint: path to the state-dict file (e.g. VGGT-1B ``model.pt``); never downloaded.
    device: torch device string; resolution: input width (multiple of 14, VGGT uses 518).
    """

    name = "vggt"

    def __init__(self, checkpoint: str | Path | None = None, device: str = "cpu", resolution: int = 518) -> None:
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.device = device
        self.resolution = int(resolution)
        self._model = None

    def _load(self):
        if self._model is not None:
            return self._model
        try:
            from vggt.models.vggt import VGGT
        except ImportError as e:
            raise ViewAlignerUnavailable(
                "view aligner 'vggt' needs the 'vggt' package (facebookresearch/vggt), which is not "
                f"installed ({e}); install it or use view_aligner='geometric'") from e
        if self.checkpoint is None:
            raise ViewAlignerUnavailable("view aligner 'vggt' needs a local checkpoint: set "
                                         "AlignConfig.view_aligner_options={'checkpoint': '/path/to/model.pt'}")
        if not self.checkpoint.is_file():
            raise ViewAlignerUnavailable(f"view aligner 'vggt': checkpoint file not found: {self.checkpoint} "
                                         "(weights are never downloaded)")
        import torch

        model = VGGT()
        state = torch.load(self.checkpoint, map_location=self.device)
        model.load_state_dict(state)
        self._model = model.to(self.device).eval()
        return self._model

    def _preprocess(self, images):
        import cv2
        import torch

        W = self.resolution
        out = []
        for img in images:
            h, w = img.shape[:2]
            H = max(14, int(round(h * W / w / 14.0)) * 14)
            out.append(cv2.resize(np.asarray(img), (W, H), interpolation=cv2.INTER_AREA))
        H = min(o.shape[0] for o in out)
        arr = np.stack([o[:H] for o in out]).astype(np.float32) / 255.0
        return torch.from_numpy(arr).permute(0, 3, 1, 2).to(self.device)

    def estimate(self, images, intrinsics, depths=None) -> ViewAlignment:
        """Depths are ignored (VGGT estimates its own geometry)."""
        import torch

        _check_inputs(images, intrinsics, depths)
        model = self._load()
        from vggt.utils.pose_enc import pose_encoding_to_extri_intri

        x = self._preprocess(images)
        with torch.no_grad():
            pred = model(x)
            extri, _ = pose_encoding_to_extri_intri(pred["pose_enc"], tuple(x.shape[-2:]))
        extri = np.asarray(torch.as_tensor(extri).detach().cpu().numpy(), dtype=np.float64)
        extri = extri.reshape(-1, *extri.shape[-2:])
        T = vggt_extrinsics_to_T_world_cam(extri)
        conf = 1.0
        if isinstance(pred, dict) and "depth_conf" in pred:
            c = torch.as_tensor(pred["depth_conf"]).float()
            conf = float(torch.clamp(c.mean() / (1.0 + c.mean()), 0.0, 1.0))
        M = len(images)
        return ViewAlignment(T, conf, np.ones(M, dtype=bool), np.full(M, -1, dtype=np.int64), False, self.name)
