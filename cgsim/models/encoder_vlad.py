"""The default keyframe encoder: dense RootSIFT + VLAD + colour layout + learned whitening (no download).

Pipeline for one image (every constant below comes from the artifact, so training and use
cannot disagree):

1. resize to the working size (``work_size``, area interpolation) and convert to grey;
2. upright SIFT descriptors on a dense grid (``step`` px) at a few cell sizes
   (``bin_sizes`` px): at 160x120 a detector finds ~80 keypoints, too few on flat walls for
   a stable histogram; a grid covers the whole view (:func:`dense_rootsift`);
3. RootSIFT (L1-normalise, square root: Arandjelovic & Zisserman 2012) with the Lab chroma
   of each point appended (``color_weight``), centred and projected on the ``local_dim``
   principal components of training descriptors;
4. VLAD against a k-means codebook [k, local_dim] (hard assignment, sum of residuals);
   signed square root ("power" normalisation, against bursty repeated textures), then
   intra-normalisation (L2 per cluster: Arandjelovic & Zisserman 2013, "All about VLAD"),
   then a global L2;
5. optionally PCA-whitening (``pca_proj`` with rows; eigenvalues regularised so that noise
   directions are not blown up, Jegou & Chum 2012); the shipped artifact has none
   (``pca_proj`` with 0 rows): the VLAD itself is the encoding, since on held-out
   procedural apartments every PCA-whitening we tried lost precision against it;
6. a colour-layout block appended: per cell of a ``hist_grid`` split of the image, a
   histogram of HSV hue x saturation (``hist_bins[0]`` squared bins) and value
   (``hist_bins[1]`` bins), square-rooted and L2-normalised per cell, minus the training
   mean (``hist_mean``), times ``hist_weight``; then a global L2;
7. learned discriminative whitening of that vector (version 3; ``post_proj`` with rows):
   ``y = post_proj @ (x - post_mean)``, then L2. The projection is fitted on pairs of
   keyframes of *training* scenes labelled by ground-truth covisibility (Radenovic, Tolias &
   Chum, "Fine-tuning CNN image retrieval with no human annotation", TPAMI 2018, section
   "learned whitening"): whiten by the (shrunk) covariance of the differences of covisible
   pairs, then rotate onto the principal axes of the whitened differences of non-covisible
   pairs. It learns which directions of the hand-made descriptor vary between views of the
   same place (down-weighted) and which separate places. ``post_proj`` with 0 rows: no
   projection (version-2 artifacts are still read that way).

The artifact is an ``.npz`` written by :mod:`cgsim.models.train_codebook`; see
:data:`ARTIFACT_KEYS` for its contents.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from .encoder import EncoderArtifactError, check_rgb

__all__ = ["VladEncoder", "DEFAULT_ARTIFACT", "ARTIFACT_KEYS", "ARTIFACT_VERSION", "READABLE_VERSIONS",
           "dense_rootsift", "local_descriptors", "vlad_aggregate", "color_layout", "load_artifact"]

DEFAULT_ARTIFACT = Path(__file__).resolve().parent / "data" / "vlad_codebook.npz"
ARTIFACT_VERSION = 3
READABLE_VERSIONS = (2, 3)   # version 2 = no learned-whitening stage
LOCAL_RAW_DIM = 130   # RootSIFT (128) + Lab chroma (2)

ARTIFACT_KEYS: dict[str, str] = {
    "version": "int, ARTIFACT_VERSION",
    "work_size": "int [2]: (width, height) images are resized to",
    "step": "int: grid spacing in working-size pixels",
    "bin_sizes": "int [S]: SIFT cell sizes (px; a descriptor spans 4 cells) at every grid point",
    "contrast_min": "float: points with less mean gradient (grey levels / px) are dropped",
    "color_weight": "float: weight of the 2 Lab chroma values appended to each RootSIFT",
    "local_mean": "float32 [130]: mean local descriptor (RootSIFT + weighted chroma)",
    "local_proj": "float32 [local_dim, 130]: principal axes of the local descriptors (rows)",
    "centers": "float32 [k, local_dim]: k-means codebook",
    "pca_mean": "float32 [k * local_dim]: mean VLAD vector (subtracted before pca_proj; unused without it)",
    "pca_proj": "int8 [P, k * local_dim]: PCA-whitening rows (divided by sqrt(eig + reg)), quantised; "
                "P = 0: no projection, the VLAD block is the raw VLAD",
    "pca_scale": "float32 [P]: per-row scale of pca_proj (projection = pca_proj * pca_scale[:, None])",
    "hist_grid": "int [2]: (columns, rows) of the colour-layout cells",
    "hist_bins": "int [2]: hue/saturation bins (each; hue x sat = bins^2 per cell), value bins",
    "hist_weight": "float: weight of the colour-layout block against the unit-norm VLAD block",
    "hist_mean": "float32 [cells * (hs_bins^2 + v_bins)]: mean colour-layout block of the training images",
    "post_mean": "float32 [D0]: mean of the training encodings (D0 = VLAD block + colour block), version 3",
    "post_proj": "int8 [P, D0]: learned-whitening rows, quantised (P = 0: none); version 3",
    "post_scale": "float32 [P]: per-row scale of post_proj; version 3",
    "meta": "str: JSON training record (scenes, counts, seed)",
}
V3_KEYS = ("post_mean", "post_proj", "post_scale")


def _triangle_kernel(bin_size: int) -> np.ndarray:
    """1D bilinear spatial-binning weights of one SIFT cell (half-width ``bin_size``)."""
    r = np.arange(-bin_size + 1, bin_size, dtype=np.float32)
    k = 1.0 - np.abs(r) / bin_size
    return k.reshape(-1, 1)


def dense_rootsift(gray: np.ndarray, step: int, bin_sizes, contrast_min: float = 1.0,
                   return_points: bool = False):
    """Dense upright SIFT descriptors (vlfeat's DSIFT construction), as RootSIFT.

    gray [H, W] uint8 or float in [0, 255]. For every bin size b (pixels per cell; the
    descriptor covers 4b x 4b) and every grid point (step ``step``, starting at step / 2):
    8 orientation channels of gradient magnitude (linear interpolation between bins),
    pooled with a bilinear (triangle) window per cell, 4 x 4 cells, Gaussian weighted
    (sigma = 2b) -> 128 values; SIFT normalisation (L2, clip at 0.2, L2), then RootSIFT
    (L1, square root). Points whose pooled gradient magnitude (mean per cell, grey levels per
    pixel) is below ``contrast_min`` are dropped: on a flat wall the normalisation would only
    amplify render noise. Returns desc [N, 128] float32 (and points [N, 3] = x, y, b when
    ``return_points``). OpenCV's ``SIFT.compute`` does the same job at ~0.3 ms per point on
    these CPUs (hundreds of ms per image); this one takes a few ms.
    """
    import cv2

    g = np.asarray(gray, dtype=np.float32)
    H, W = g.shape
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1, borderType=cv2.BORDER_REFLECT) * 0.5
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1, borderType=cv2.BORDER_REFLECT) * 0.5
    mag, ang = cv2.cartToPolar(gx, gy)
    o = ang * (8.0 / (2.0 * np.pi))
    b0 = np.floor(o).astype(np.int64)
    w1 = o - b0
    b0 %= 8
    b1 = (b0 + 1) % 8
    m0, m1 = mag * (1.0 - w1), mag * w1
    chans = np.stack([np.where(b0 == i, m0, 0.0) + np.where(b1 == i, m1, 0.0) for i in range(8)]).astype(np.float32)
    descs, pts = [], []
    for b in bin_sizes:
        b = int(b)
        k = _triangle_kernel(b)
        pooled = np.stack([cv2.sepFilter2D(c, -1, k, k, borderType=cv2.BORDER_REFLECT) for c in chans])
        xs = np.arange(step / 2.0, W, step)
        ys = np.arange(step / 2.0, H, step)
        px, py = np.meshgrid(xs, ys)
        px, py = px.ravel(), py.ravel()
        offs = (np.arange(4) - 1.5) * b                         # cell centres around the point
        cx = np.clip(np.round(px[:, None] + offs[None]).astype(np.int64), 0, W - 1)   # [N, 4]
        cy = np.clip(np.round(py[:, None] + offs[None]).astype(np.int64), 0, H - 1)
        gw = np.exp(-(offs ** 2) / (2.0 * (2.0 * b) ** 2)).astype(np.float32)
        # [N, 4 (y), 4 (x), 8] -> 128 in SIFT order (row of cells, column of cells, orientation)
        d = pooled[:, cy[:, :, None], cx[:, None, :]]            # [8, N, 4, 4]
        d = np.transpose(d, (1, 2, 3, 0)) * (gw[:, None] * gw[None, :])[None, :, :, None]
        d = d.reshape(len(px), 128)
        energy = d.sum(1) / (16.0 * b * b)
        keep = energy >= contrast_min
        d = d[keep]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        d = np.minimum(d, 0.2)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        descs.append(d)
        pts.append(np.stack([px[keep], py[keep], np.full(int(keep.sum()), float(b))], 1))
    d = np.concatenate(descs) if descs else np.zeros((0, 128), np.float32)
    d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12)).astype(np.float32)
    return (d, np.concatenate(pts)) if return_points else d


def local_descriptors(rgb_work: np.ndarray, step: int, bin_sizes, contrast_min: float,
                      color_weight: float) -> np.ndarray:
    """Dense RootSIFT of the grey image + ``color_weight`` x Lab chroma (a, b in [-0.5, 0.5],
    box-averaged over 2 * step + 1 px) at each point -> [N, 130] float32.

    Why colour: our rooms differ most in wall paint and floor, which grey gradients ignore;
    on the apartment benchmark the chroma term lifts precision at recall 0.6 from ~0.5 to
    the figures in docs/place_recognition.md.
    """
    import cv2

    gray = cv2.cvtColor(rgb_work, cv2.COLOR_RGB2GRAY)
    d, pts = dense_rootsift(gray, step, bin_sizes, contrast_min, return_points=True)
    lab = cv2.cvtColor(rgb_work, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab = cv2.blur(lab, (2 * step + 1, 2 * step + 1))
    px = np.clip(pts[:, 0].astype(np.int64), 0, rgb_work.shape[1] - 1)
    py = np.clip(pts[:, 1].astype(np.int64), 0, rgb_work.shape[0] - 1)
    chroma = lab[py, px, 1:] / 255.0 - 0.5
    return np.concatenate([d, color_weight * chroma], axis=1).astype(np.float32)


def vlad_aggregate(x: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """VLAD of local descriptors x [N, d] against centers [k, d] -> [k * d] float32, unit norm.

    Hard assignment, residual sums, signed square root, per-cluster L2, global L2.
    Empty clusters stay zero.
    """
    x = np.asarray(x, dtype=np.float32)
    c = np.asarray(centers, dtype=np.float32)
    k, d = c.shape
    d2 = (x * x).sum(1, keepdims=True) - 2.0 * x @ c.T + (c * c).sum(1)[None]
    a = np.argmin(d2, axis=1)
    v = np.zeros((k, d), dtype=np.float32)
    np.add.at(v, a, x - c[a])
    v = np.sign(v) * np.sqrt(np.abs(v))
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = v.ravel()
    return v / max(float(np.linalg.norm(v)), 1e-12)


def color_layout(rgb_work: np.ndarray, grid=(2, 2), bins=(4, 4)) -> np.ndarray:
    """Per-cell HSV histograms of an RGB image -> [gx * gy * (hs^2 + v)] float32, unit norm.

    The image is split into ``grid`` = (gx, gy) cells; each cell gets a hard-binned histogram
    of hue x saturation (hs x hs bins) and one of value (v bins), square-rooted (Hellinger)
    and L2-normalised per cell, all cells weighted equally. It keeps where in the view the
    paint and floor colours are, which the orderless VLAD drops.
    """
    import cv2

    gx, gy = int(grid[0]), int(grid[1])
    hs, nv = int(bins[0]), int(bins[1])
    x = cv2.cvtColor(rgb_work, cv2.COLOR_RGB2HSV_FULL)
    H, W = x.shape[:2]
    ih = np.minimum(x[..., 0].astype(np.int64) * hs // 256, hs - 1)
    isat = np.minimum(x[..., 1].astype(np.int64) * hs // 256, hs - 1)
    iv = np.minimum(x[..., 2].astype(np.int64) * nv // 256, nv - 1)
    cy = np.minimum(np.arange(H) * gy // H, gy - 1)[:, None]
    cx = np.minimum(np.arange(W) * gx // W, gx - 1)[None, :]
    cell = (cy * gx + cx).ravel()
    n = gx * gy
    hc = np.bincount(cell * hs * hs + (ih * hs + isat).ravel(), minlength=n * hs * hs).reshape(n, -1)
    hv = np.bincount(cell * nv + iv.ravel(), minlength=n * nv).reshape(n, -1)
    h = np.concatenate([hc, hv], 1).astype(np.float32)
    h = np.sqrt(h / np.maximum(h.sum(1, keepdims=True), 1.0))
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    v = h.ravel()
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def load_artifact(path: str | Path) -> dict:
    """Read and validate a VLAD artifact; raises :class:`EncoderArtifactError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise EncoderArtifactError(
            f"VLAD codebook {path} not found; regenerate it with "
            f"`python -m cgsim.models.train_codebook --out {path}`")
    try:
        with np.load(path, allow_pickle=False) as z:
            art = {key: z[key] for key in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise EncoderArtifactError(f"VLAD codebook {path} is not a readable .npz file: {e}") from e
    if "version" not in art or np.shape(art["version"]) != () or int(art["version"]) not in READABLE_VERSIONS:
        v = int(art["version"]) if "version" in art and np.shape(art["version"]) == () else art.get("version")
        raise EncoderArtifactError(
            f"VLAD codebook {path} has version {v}, this code reads {list(READABLE_VERSIONS)}")
    version = int(art["version"])
    need = [key for key in ARTIFACT_KEYS if version >= 3 or key not in V3_KEYS]
    missing = [key for key in need if key not in art]
    if missing:
        raise EncoderArtifactError(f"VLAD codebook {path} lacks {missing}; expected keys {need}")
    if version < 3:                       # no learned-whitening stage
        d0 = (art["pca_proj"].shape[0] or art["pca_mean"].shape[0]) + art["hist_mean"].shape[0]
        art["post_mean"] = np.zeros(d0, np.float32)
        art["post_proj"] = np.zeros((0, d0), np.int8)
        art["post_scale"] = np.zeros(0, np.float32)
    lm, lp, c = art["local_mean"], art["local_proj"], art["centers"]
    pm, pp = art["pca_mean"], art["pca_proj"]
    ok = (lm.shape == (LOCAL_RAW_DIM,) and lp.ndim == 2 and lp.shape[1] == LOCAL_RAW_DIM and c.ndim == 2
          and c.shape[1] == lp.shape[0] and pm.shape == (c.shape[0] * c.shape[1],)
          and pp.ndim == 2 and pp.shape[1] == pm.shape[0] and 0 <= pp.shape[0] <= pm.shape[0]
          and art["pca_scale"].shape == (pp.shape[0],)
          and art["hist_grid"].shape == (2,) and art["hist_bins"].shape == (2,)
          and np.all(art["hist_grid"] > 0) and np.all(art["hist_bins"] > 0)
          and art["hist_mean"].shape == (int(np.prod(art["hist_grid"])) * (int(art["hist_bins"][0]) ** 2
                                                                              + int(art["hist_bins"][1])),)
          and art["work_size"].shape == (2,) and art["bin_sizes"].ndim == 1 and art["bin_sizes"].size > 0)
    if ok:
        d0 = (pp.shape[0] or pm.shape[0]) + art["hist_mean"].shape[0]
        qp = art["post_proj"]
        ok = (art["post_mean"].shape == (d0,) and qp.ndim == 2 and qp.shape[1] == d0
              and 0 <= qp.shape[0] <= d0 and art["post_scale"].shape == (qp.shape[0],))
    if not ok:
        shapes = {key: tuple(np.shape(art[key])) for key in ARTIFACT_KEYS if key != "meta"}
        raise EncoderArtifactError(f"VLAD codebook {path} has inconsistent array shapes {shapes}")
    for key in ("local_mean", "local_proj", "centers", "pca_mean", "pca_scale", "hist_mean", "hist_weight",
                "post_mean", "post_scale"):
        if not np.all(np.isfinite(art[key])):
            raise EncoderArtifactError(f"VLAD codebook {path}: {key} contains NaN or inf")
    try:
        art["meta"] = json.loads(str(art["meta"]))
    except ValueError as e:
        raise EncoderArtifactError(f"VLAD codebook {path}: meta is not JSON: {e}") from e
    return art


class VladEncoder:
    """Dense RootSIFT + VLAD + colour layout + learned whitening (module docstring); ``dim``
    from the artifact (976 for the shipped version-3 one; ``pre_dim``: before step 7).

    path: the artifact (default: the shipped ``cgsim/models/data/vlad_codebook.npz``).
    The artifact is read once, here; :meth:`encode` is pure numpy/OpenCV.
    """

    name = "vlad"

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else DEFAULT_ARTIFACT
        art = load_artifact(self.path)
        self.meta = art["meta"]
        self.work_size = (int(art["work_size"][0]), int(art["work_size"][1]))
        self.step = int(art["step"])
        self.bin_sizes = tuple(int(b) for b in art["bin_sizes"])
        self.contrast_min = float(art["contrast_min"])
        self.color_weight = float(art["color_weight"])
        self._local_mean = art["local_mean"].astype(np.float32)
        self._local_proj = art["local_proj"].astype(np.float32)
        self._centers = art["centers"].astype(np.float32)
        self._pca_mean = art["pca_mean"].astype(np.float32)
        self._pca_proj = art["pca_proj"].astype(np.float32) * art["pca_scale"].astype(np.float32)[:, None]
        self.hist_grid = (int(art["hist_grid"][0]), int(art["hist_grid"][1]))
        self.hist_bins = (int(art["hist_bins"][0]), int(art["hist_bins"][1]))
        self.hist_weight = float(art["hist_weight"])
        self._hist_mean = art["hist_mean"].astype(np.float32)
        self._post_mean = art["post_mean"].astype(np.float32)
        self._post_proj = art["post_proj"].astype(np.float32) * art["post_scale"].astype(np.float32)[:, None]
        self.version = int(art["version"])
        vdim = int(self._pca_proj.shape[0]) or int(self._pca_mean.shape[0])
        self.pre_dim = vdim + int(self._hist_mean.shape[0])
        self.dim = int(self._post_proj.shape[0]) or self.pre_dim
        self.k = int(self._centers.shape[0])

    def __repr__(self) -> str:
        return (f"VladEncoder(k={self.k}, local_dim={self._centers.shape[1]}, dim={self.dim}, "
                f"work_size={self.work_size}, path={str(self.path)!r})")

    def _work(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        rgb = check_rgb(rgb, "vlad encoder")
        W, H = self.work_size
        if rgb.shape[:2] != (H, W):
            rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
        return rgb

    def local_features(self, rgb: np.ndarray) -> np.ndarray:
        """Projected local descriptors of an image: [N, local_dim] float32."""
        rgb = self._work(rgb)
        d = local_descriptors(rgb, self.step, self.bin_sizes, self.contrast_min, self.color_weight)
        return (d - self._local_mean) @ self._local_proj.T

    def raw_vlad(self, rgb: np.ndarray) -> np.ndarray:
        """The un-projected VLAD vector [k * local_dim] float32 (unit norm)."""
        return vlad_aggregate(self.local_features(rgb), self._centers)

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """rgb [H, W, 3] uint8 (any size; resized to ``work_size``) -> [dim] float32, unit norm."""
        y = self.pre_encode(rgb)
        if self._post_proj.shape[0]:
            y = self._post_proj @ (y - self._post_mean)
            n = float(np.linalg.norm(y))
            y = y / n if n > 0 else y
        return y.astype(np.float32)

    def pre_encode(self, rgb: np.ndarray) -> np.ndarray:
        """Steps 1-6 (VLAD block + colour block, unit norm) -> [pre_dim] float32: the input of
        the learned whitening (what :mod:`cgsim.models.train_codebook` fits it on)."""
        rgb = self._work(rgb)
        v = self.raw_vlad(rgb)
        if self._pca_proj.shape[0]:
            v = (v - self._pca_mean) @ self._pca_proj.T
            v /= max(float(np.linalg.norm(v)), 1e-12)
        h = self.hist_weight * (color_layout(rgb, self.hist_grid, self.hist_bins) - self._hist_mean)
        y = np.concatenate([v, h])
        n = float(np.linalg.norm(y))
        return (y / n if n > 0 else y).astype(np.float32)
