"""Differentiable Gaussian-splat rendering: the public ``render`` and backend dispatch.

    out = render(gmap, T_world_cam, K, width, height, pose_delta=xi)
    loss = (out.color - image).abs().mean()
    loss.backward()          # -> xi.grad and every Gaussian parameter's .grad

Backends (same maths, tested against each other, docs/rasterizer.md):
  ``"numba"``  CPU, hand-written backward (default on CPU);
  ``"torch"``  pure-PyTorch reference, autograd backward (slow, for tests);
  ``"gsplat"`` CUDA via gsplat (only when tensors are on CUDA and gsplat imports);
  ``"auto"``   gsplat when possible, else numba.

Pose convention: the camera used is ``T_cam_world' = se3_exp(pose_delta) @ inv(T_world_cam)``
-- a left perturbation of world->camera, twist (rho, phi), translation first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cgsim.geometry import se3_exp_torch

BACKENDS = ("auto", "numba", "torch", "gsplat")


@dataclass(frozen=True, slots=True)
class RasterCamera:
    """Pinhole camera for one render: intrinsics in pixels, image size, depth range in metres."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float
    far: float


@dataclass(frozen=True, slots=True)
class RenderOutput:
    """Result of :func:`render` (torch tensors on the Gaussians' device).

    color:   [H, W, 3] composited RGB incl. background ``C + T_final * bg`` (not clamped).
    depth:   [H, W] expected z-depth in metres, ``sum_i w_i z_i / O`` where O > 0, else 0
             (z of each Gaussian's mean along the optical axis).
    opacity: [H, W] accumulated opacity ``O = sum_i w_i = 1 - T_final``.
    visible: [N] bool, projected in the depth range with a footprint overlapping the image
             (the frustum-culling result; use it for covisibility).
    radii:   [N] int32 footprint half-extent in pixels (0 when culled).
    backend: the backend that ran.
    n_alpha_evals: alpha evaluations in the forward (numba backend; -1 otherwise).
    """

    color: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    visible: torch.Tensor
    radii: torch.Tensor
    backend: str
    n_alpha_evals: int = -1


_FIELDS = {"means": 3, "quats": 4, "log_scales": 3, "opacity_logits": None, "colors": 3}


def _nonfinite(t: torch.Tensor) -> bool:
    if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64) and t.is_contiguous():
        # One vectorised numba pass over the zero-copy view: no temporaries (torch.isfinite
        # and np.isfinite both allocate an [N, k] bool array per field).
        from .raster_numba import _nonfinite as nf
        return bool(nf(t.detach().numpy()))
    return not bool(torch.isfinite(t).all())


def _check_finite(name: str, t: torch.Tensor) -> None:
    if _nonfinite(t):
        raise ValueError(f"render: '{name}' contains NaN or inf")


def _gaussian_tensors(gmap: Any) -> dict[str, torch.Tensor]:
    """Read and validate the five Gaussian attributes (duck typing)."""
    out = {}
    for name, cols in _FIELDS.items():
        if not hasattr(gmap, name):
            raise ValueError(f"render: the Gaussian map has no attribute '{name}'")
        t = getattr(gmap, name)
        if not isinstance(t, torch.Tensor):
            t = torch.as_tensor(np.asarray(t), dtype=torch.float32)
        if not t.is_floating_point():
            raise ValueError(f"render: '{name}' must be a floating tensor, got {t.dtype}")
        out[name] = t
    n = out["means"].shape[0] if out["means"].dim() == 2 else -1
    for name, cols in _FIELDS.items():
        t = out[name]
        want = (n,) if cols is None else (n, cols)
        if n < 0 or tuple(t.shape) != want:
            raise ValueError(f"render: '{name}' must have shape {list(want) if n >= 0 else ['N', cols]}, "
                             f"got {list(t.shape)}")
        _check_finite(name, t)
    dt = out["means"].dtype
    for name, t in out.items():
        if t.dtype != dt:
            raise ValueError(f"render: '{name}' has dtype {t.dtype}, expected {dt} like 'means'")
    return out


def _as_tensor(name: str, x, shape: tuple, dtype, device) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    if tuple(t.shape) != shape:
        raise ValueError(f"render: '{name}' must have shape {list(shape)}, got {list(t.shape)}")
    t = t.to(dtype=dtype, device=device)
    _check_finite(name, t)
    return t


def _as_np64(name: str, x, shape: tuple) -> np.ndarray:
    """A small camera input as a float64 numpy array, validated (numpy fast path)."""
    a = (x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x))
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"render: '{name}' must have shape {list(shape)}, got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"render: '{name}' contains NaN or inf")
    return a


# ---------------------------------------------------------------- pose chain in numpy

def _so3_exp_coeffs(phi: np.ndarray):
    """(theta2, a, b, c) of se3_exp_torch: R = I + a K + b K^2, V = I + b K + c K^2, with
    the same small-angle branch (theta^2 < 1e-10) so values and derivatives match it."""
    th2 = float(phi @ phi)
    if th2 < 1e-10:
        return th2, 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0, True
    th = math.sqrt(th2)
    s, co = math.sin(th), math.cos(th)
    return th2, s / th, (1.0 - co) / th2, (th - s) / (th2 * th), False


def _hat(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def se3_exp_np(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], t [3]) of ``se3_exp_torch(xi)`` in float64 numpy (same formula/branches)."""
    rho, phi = xi[:3], xi[3:]
    _, a, b, c, _ = _so3_exp_coeffs(phi)
    Kx = _hat(phi)
    K2 = Kx @ Kx
    R = np.eye(3) + a * Kx + b * K2
    V = np.eye(3) + b * Kx + c * K2
    return R, V @ rho


def se3_exp_vjp(xi: np.ndarray, gR: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """dL/dxi [6] given dL/dR [3, 3] and dL/dt [3] of ``(R, t) = se3_exp_np(xi)``.

    Exact (product rule on R = I + a K + b K^2, t = (I + b K + c K^2) rho, with the
    derivatives of a, b, c in theta), the same function autograd differentiates through
    se3_exp_torch, small-angle branch included.
    """
    rho, phi = xi[:3], xi[3:]
    th2, a, b, c, small = _so3_exp_coeffs(phi)
    # d(a, b, c)/d(theta^2): the derivative of each coefficient along phi is 2 phi * that.
    if small:
        da, db, dc = -1.0 / 6.0, -1.0 / 24.0, -1.0 / 120.0
    else:
        th = math.sqrt(th2)
        s, co = math.sin(th), math.cos(th)
        # d/d(th2) = (1 / (2 th)) d/dth
        da = (co / th - s / th2) / (2.0 * th)
        db = (s / th2 - 2.0 * (1.0 - co) / (th2 * th)) / (2.0 * th)
        dc = ((1.0 - co) / (th2 * th) - 3.0 * (th - s) / (th2 * th2)) / (2.0 * th)
    Kx = _hat(phi)
    K2 = Kx @ Kx
    V = np.eye(3) + b * Kx + c * K2
    g = np.empty(6)
    g[:3] = V.T @ gt
    # t = V rho -> dL/dV = gt rho^T; R and V are both I + p K + q K^2 in phi.
    gV = np.outer(gt, rho)
    # L depends on phi through K (linear), K^2 and the coefficients.
    # d/dphi_k of (p K + q K^2) = 2 phi_k (p' K + q' K^2) + p E_k + q (E_k K + K E_k).
    sK = float((gR * Kx).sum()) * da + float((gR * K2).sum()) * db \
        + float((gV * Kx).sum()) * db + float((gV * K2).sum()) * dc
    # sum_ij G_ij (E_k K + K E_k)_ij = <G K^T + K^T G, E_k>; <M, E_k> = vee-part of M.
    MR = a * gR + b * (gR @ Kx.T + Kx.T @ gR) + b * gV + c * (gV @ Kx.T + Kx.T @ gV)
    # E_k = hat(e_k): <M, E_k> = M[2,1] - M[1,2] (k=0), M[0,2] - M[2,0], M[1,0] - M[0,1].
    vee = np.array([MR[2, 1] - MR[1, 2], MR[0, 2] - MR[2, 0], MR[1, 0] - MR[0, 1]])
    g[3:] = 2.0 * phi * sK + vee
    return g


def world_to_camera(T_world_cam: torch.Tensor, pose_delta: torch.Tensor | None):
    """(R_cw [3, 3], t_cw [3]) of ``se3_exp(pose_delta) @ inv(T_world_cam)``, differentiable."""
    R_wc, t_wc = T_world_cam[:3, :3], T_world_cam[:3, 3]
    R_cw = R_wc.T
    t_cw = -(R_cw @ t_wc)
    if pose_delta is not None:
        E = se3_exp_torch(pose_delta)
        R_cw = E[:3, :3] @ R_cw
        t_cw = E[:3, :3] @ t_cw + E[:3, 3]
    return R_cw, t_cw


def _gsplat_usable(device: torch.device) -> bool:
    if device.type != "cuda":
        return False
    from . import raster_gsplat
    return raster_gsplat.available()


def _resolve_backend(backend: str, device: torch.device) -> str:
    """"auto" -> gsplat where it is usable for maps on ``device``, else numba."""
    if backend == "auto":
        return "gsplat" if _gsplat_usable(device) else "numba"
    return backend


def planar_depth_available(backend: str, device: torch.device | str = "cpu") -> bool:
    """Whether ``render(..., depth_mode="planar")`` runs for this backend on maps on ``device``:
    the numba backend, which "auto" resolves to unless gsplat is usable there."""
    device = torch.device(device)
    return _resolve_backend(backend, device) == "numba" and device.type == "cpu"


def render(gmap: Any, T_world_cam, K, width: int, height: int, *, backend: str = "auto",
           background=None, pose_delta: torch.Tensor | None = None, pose_only: bool = False,
           near: float = 0.01, far: float = 100.0, tile_size: int = 16,
           depth_mode: str = "expected") -> RenderOutput:
    """Render a Gaussian map from one camera, differentiably.

    Args:
        gmap: any object with torch float tensors ``means [N, 3]`` (world, m), ``quats
            [N, 4]`` (w, x, y, z, any norm), ``log_scales [N, 3]`` (ln m),
            ``opacity_logits [N]`` and ``colors [N, 3]`` (RGB, used as is).
        T_world_cam: [4, 4] camera->world (OpenCV camera), numpy or torch.
        K: [3, 3] pinhole intrinsics in pixels (pixel centres at integer coordinates), or a
            CameraIntrinsics (its .K).
        width, height: image size in pixels.
        backend: "auto" | "numba" | "torch" | "gsplat".
        background: RGB [3] composited as ``C + T_final * bg``; None means black.
        pose_delta: optional [6] twist (rho, phi); the camera is
            ``T_cam_world' = se3_exp(pose_delta) @ inv(T_world_cam)``.
        pose_only: detach the Gaussian parameters so the backward only produces the
            pose gradient (tracking); the numba backward then skips the per-Gaussian
            parameter chain.
        near, far: depth range in metres; Gaussians with mean z outside are culled.
        tile_size: tile edge in pixels for binning (16 default).
        depth_mode: "expected" (sum_i w_i z_i / O with each Gaussian's centre depth z_i, the
            usual 3DGS depth) or "planar" (each flat Gaussian contributes the depth of its
            own plane along the pixel's ray: unbiased on slanted surfaces, where the centre
            depths of the front splats pull the expected depth towards the camera;
            ``raster_numba.forward``). "planar" is numba only and not differentiable: call it
            under ``torch.no_grad()`` or with tensors that need no gradient.
    Returns:
        :class:`RenderOutput`.
    Raises:
        ValueError: bad shapes, NaN/inf in any input (the message names the field),
            unknown backend, or non-positive image size.
    """
    if hasattr(K, "K") and hasattr(K, "width"):  # a CameraIntrinsics: its matrix
        K = K.K
    if backend not in BACKENDS:
        raise ValueError(f"render: backend must be one of {BACKENDS}, got {backend!r}")
    if depth_mode not in ("expected", "planar"):
        raise ValueError(f"render: depth_mode must be 'expected' or 'planar', got {depth_mode!r}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"render: width and height must be positive, got {width}x{height}")
    if not (0.0 < near < far):
        raise ValueError(f"render: need 0 < near < far, got near={near}, far={far}")
    g = _gaussian_tensors(gmap)
    dt, dev = g["means"].dtype, g["means"].device
    backend = _resolve_backend(backend, dev)
    planar = depth_mode == "planar"
    if planar:
        if backend != "numba":
            raise ValueError(f"render: depth_mode='planar' needs the numba backend, got {backend!r}")
        wants_grad = torch.is_grad_enabled() and (
            any(t.requires_grad for t in g.values())
            or (isinstance(pose_delta, torch.Tensor) and pose_delta.requires_grad)
            or (isinstance(T_world_cam, torch.Tensor) and T_world_cam.requires_grad))
        if wants_grad:
            raise ValueError("render: depth_mode='planar' is not differentiable; render under "
                             "torch.no_grad() or detach the inputs")
    # The numba backend composes the camera in float64 numpy and chains the pose gradient
    # itself (se3_exp_vjp), unless T_world_cam itself needs a gradient: then the camera is
    # built with torch ops as for the other backends.
    fast = backend == "numba" and not (isinstance(T_world_cam, torch.Tensor)
                                       and T_world_cam.requires_grad)
    if fast:
        T64 = _as_np64("T_world_cam", T_world_cam, (4, 4))
    else:
        T_wc = _as_tensor("T_world_cam", T_world_cam, (4, 4), dt, dev)
    Kn = _as_np64("K", K, (3, 3))
    fx, fy, cx, cy = (float(Kn[0, 0]), float(Kn[1, 1]), float(Kn[0, 2]), float(Kn[1, 2]))
    if fx <= 0 or fy <= 0:
        raise ValueError(f"render: 'K' must have positive focal lengths, got fx={fx}, fy={fy}")
    if pose_delta is not None:
        pose_delta = _as_tensor("pose_delta", pose_delta, (6,), dt, dev)
    bg = None
    if background is not None:
        bg = _as_tensor("background", background, (3,), dt, dev)
    if pose_only:
        g = {k: v.detach() for k, v in g.items()}
    cam = RasterCamera(fx, fy, cx, cy, width, height, float(near), float(far))

    n_eval = -1
    gt = (g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["colors"])
    if fast:
        if dev.type != "cpu":
            raise ValueError("render: the numba backend needs CPU tensors; use backend='gsplat' on CUDA")
        R0 = T64[:3, :3].T.copy()
        cfg = _NumbaCfg(cam, tile_size, R0, -(R0 @ T64[:3, 3]), grad=torch.is_grad_enabled(),
                        planar=planar)
        color, dacc, opac, visible, radii = _NumbaRasterize.apply(*gt, pose_delta, None, None, cfg)
        n_eval = cfg.n_eval
    else:
        R_cw, t_cw = world_to_camera(T_wc, pose_delta)
        if backend == "torch":
            from .raster_torch import rasterize_torch
            color, dacc, opac, visible, radii = rasterize_torch(*gt, R_cw, t_cw, cam, tile=tile_size)
        elif backend == "gsplat":
            from .raster_gsplat import rasterize_gsplat
            color, dacc, opac, visible, radii = rasterize_gsplat(*gt, R_cw, t_cw, cam, tile=tile_size)
        else:
            cfg = _NumbaCfg(cam, tile_size, None, None, grad=torch.is_grad_enabled(), planar=planar)
            color, dacc, opac, visible, radii = _NumbaRasterize.apply(*gt, None, R_cw, t_cw, cfg)
            n_eval = cfg.n_eval

    if bg is not None:
        color = color + (1.0 - opac)[..., None] * bg
    # Expected depth: any contributor has alpha >= 1/255, so O > 0 is well away from 0.
    has = opac > 0
    depth = torch.where(has, dacc / torch.where(has, opac, torch.ones_like(opac)),
                        torch.zeros_like(dacc))
    return RenderOutput(color, depth, opac, visible, radii, backend, n_eval)


def _np(t: torch.Tensor) -> np.ndarray:
    """Zero-copy numpy view of a CPU tensor (the kernels read float32 and float64)."""
    return t.detach().numpy()


@dataclass(slots=True)
class _NumbaCfg:
    cam: RasterCamera
    tile: int
    R0: np.ndarray | None      # world->camera before pose_delta (fast path), float64
    t0: np.ndarray | None
    n_eval: int = -1
    grad: bool = True          # grad mode at the call (inside Function.forward it is always off)
    planar: bool = False       # depth_mode="planar" (forward only)


class _NumbaRasterize(torch.autograd.Function):
    """Numba forward + hand-written backward (cgsim.splat.raster_numba).

    Inputs: means, quats, log_scales, opacity_logits, colors, then either
    ``(pose_delta or None, None, None)`` with ``cfg.R0/t0`` (fast path: the camera
    ``se3_exp(pose_delta) @ (R0, t0)`` is built in float64 numpy and dL/dpose_delta is
    chained in numpy by :func:`se3_exp_vjp`) or ``(None, R_cw, t_cw)`` torch tensors
    (when T_world_cam needs a gradient). Outputs: color [H, W, 3] (no background),
    depth_acc [H, W], opacity [H, W] in the Gaussians' dtype, visible [N], radii [N].
    The Gaussian tensors are read in place (float32 or float64, no copies) and saved for
    backward, so an in-place change between forward and backward raises torch's usual
    error. When none of the Gaussian tensors needs a gradient, the backward runs the
    cheaper pose-only path.
    """

    @staticmethod
    def forward(ctx, means, quats, log_scales, opacity_logits, colors, pose_delta, R_cw, t_cw, cfg):
        from . import raster_numba as rn
        if means.device.type != "cpu":
            raise ValueError("render: the numba backend needs CPU tensors; use backend='gsplat' on CUDA")
        if R_cw is None:
            R_cw, t_cw = cfg.R0, cfg.t0
            xi = None
            if pose_delta is not None:
                xi = pose_delta.detach().cpu().numpy().astype(np.float64)
                ER, Et = se3_exp_np(xi)
                R_cw, t_cw = ER @ R_cw, ER @ t_cw + Et
            ctx.xi = xi
        else:
            R_cw = R_cw.detach().cpu().numpy().astype(np.float64)
            t_cw = t_cw.detach().cpu().numpy().astype(np.float64)
        cam = cfg.cam
        st = rn.forward(_np(means), _np(quats), _np(log_scales), _np(opacity_logits), _np(colors),
                        R_cw, t_cw, cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height,
                        cam.near, cam.far, cfg.tile,
                        # needs_input_grad stays True under torch.no_grad(): without the
                        # grad-mode test every no-grad render of a trainable map (keyframe
                        # renders, evaluation) wrote the backward's contribution log (~3 ms)
                        record=cfg.grad and any(ctx.needs_input_grad) and not cfg.planar,
                        planar_depth=cfg.planar)
        cfg.n_eval = st.n_eval_fwd
        ctx.st = st
        ctx.cfg = cfg
        ctx.save_for_backward(means, quats, log_scales, opacity_logits, colors)
        visible = torch.from_numpy(st.valid)
        radii = torch.from_numpy(st.radii)
        ctx.mark_non_differentiable(visible, radii)
        return (torch.from_numpy(st.color), torch.from_numpy(st.depth_acc),
                torch.from_numpy(st.opacity), visible, radii)

    @staticmethod
    def backward(ctx, g_color, g_dacc, g_opac, _g_vis, _g_radii):
        from . import raster_numba as rn
        ctx.saved_tensors  # noqa: B018 - raises if a Gaussian tensor was modified in place
        need = ctx.needs_input_grad
        pose_only = not any(need[:5])
        gr = rn.backward(ctx.st, _np(g_color), _np(g_dacc), _np(g_opac), pose_only=pose_only)
        dt = ctx.st.means.dtype
        tdt = torch.float32 if dt == np.float32 else torch.float64

        def t(x, i):
            return torch.from_numpy(x) if (x is not None and need[i]) else None

        g_xi = g_R = g_t = None
        if need[5]:  # fast path: chain (R_cw, t_cw) = se3_exp(xi) (R0, t0) to xi
            cfg = ctx.cfg
            gE_R = gr["R_cw"] @ cfg.R0.T + np.outer(gr["t_cw"], cfg.t0)
            g_xi = torch.from_numpy(se3_exp_vjp(ctx.xi, gE_R, gr["t_cw"])).to(tdt)
        if need[6]:
            g_R = torch.from_numpy(gr["R_cw"]).to(tdt)
        if need[7]:
            g_t = torch.from_numpy(gr["t_cw"]).to(tdt)
        return (t(gr["means"], 0), t(gr["quats"], 1), t(gr["log_scales"], 2), t(gr["logits"], 3),
                t(gr["colors"], 4), g_xi, g_R, g_t, None)


def warmup() -> None:
    """Compile (or load from numba's on-disk cache) the CPU kernels with a tiny render."""
    from types import SimpleNamespace
    g = SimpleNamespace(
        means=torch.tensor([[0.0, 0.0, 2.0]], requires_grad=True),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]], requires_grad=True),
        log_scales=torch.full((1, 3), -2.0, requires_grad=True),
        opacity_logits=torch.zeros(1, requires_grad=True),
        colors=torch.ones(1, 3, requires_grad=True))
    K = np.array([[8.0, 0, 3.5], [0, 8.0, 2.5], [0, 0, 1]])
    xi = torch.zeros(6, requires_grad=True)
    out = render(g, np.eye(4), K, 8, 6, backend="numba", pose_delta=xi)
    (out.color.sum() + out.depth.sum()).backward()
    out = render(g, np.eye(4), K, 8, 6, backend="numba", pose_delta=xi, pose_only=True)
    out.color.sum().backward()
