"""Keyframe encoders for place recognition: a Protocol, a registry and two implementations.

An agent encodes each new keyframe into one fixed-size, L2-normalised vector and sends it
through the server to the other agents (CGS-SLAM section 3.3, "Dynamic Keyframing"); a
high cosine similarity between an incoming encoding and one of the agent's own keyframes
signals overlap. Matching utilities and ground truth live in
:mod:`cgsim.models.place_recognition`.

- ``vlad`` (default, no download): dense RootSIFT + Lab chroma -> VLAD (k-means codebook,
  power and intra-normalisation) + an HSV colour-layout block -> learned discriminative
  whitening (fitted on covisibility-labelled renders of training scenes), 976 dims, from the
  artifact shipped in ``cgsim/models/data/vlad_codebook.npz`` (:mod:`cgsim.models.encoder_vlad`).
- ``netvlad``: the paper's NetVLAD (VGG16 conv5 + NetVLAD layer, optional WPCA) loaded from
  a local ``.pth``/``.pth.tar`` file; never downloaded (:mod:`cgsim.models.encoder_netvlad`).

Encodings travel as float16 (:func:`encoding_to_bytes`): 1952 bytes for ``vlad`` (the
``KeyframeEncoding`` message can also carry them as int8: 976 bytes + a 4-byte scale, with
no measurable precision loss), 64 KiB for the full 32768-dim NetVLAD (the paper's 65 KB).

Usage::

    from cgsim.models.encoder import get_encoder
    enc = get_encoder("vlad")                      # or get_encoder("netvlad", path="...pth.tar")
    v = enc.encode(rgb)                            # [enc.dim] float32, unit norm
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "KeyframeEncoder",
    "EncoderArtifactError",
    "check_rgb",
    "encoding_to_bytes",
    "encoding_from_bytes",
    "register_encoder",
    "encoder_names",
    "encoder_options",
    "get_encoder",
]


class EncoderArtifactError(ValueError):
    """An encoder's codebook or weight file is missing, corrupt or does not fit the model.

    The message names the file and what was expected. (A ``ValueError`` so that config
    validation that catches bad values also catches a bad model file.)
    """


@runtime_checkable
class KeyframeEncoder(Protocol):
    """Maps an image to a fixed-size global descriptor for place recognition.

    ``encode(rgb [H, W, 3] uint8) -> [dim] float32`` with unit L2 norm; the same image gives
    the same vector (deterministic). Any resolution is accepted (encoders resize to their
    working size). ``name`` is the registry name, ``dim`` the encoding size.
    """

    name: str
    dim: int

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        ...


def check_rgb(rgb: np.ndarray, who: str) -> np.ndarray:
    """Validate an RGB image: uint8 [H, W, 3] with H, W >= 16; returns it as a contiguous array."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{who}: expected rgb [H, W, 3], got shape {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(f"{who}: expected rgb of dtype uint8, got {a.dtype}")
    if a.shape[0] < 16 or a.shape[1] < 16:
        raise ValueError(f"{who}: image {a.shape[1]}x{a.shape[0]} is too small (>= 16x16 needed)")
    return np.ascontiguousarray(a)


def encoding_to_bytes(v: np.ndarray) -> bytes:
    """Wire form of an encoding: little-endian float16, ``2 * dim`` bytes."""
    a = np.asarray(v, dtype=np.float32)
    if a.ndim != 1:
        raise ValueError(f"encoding must be [D], got shape {a.shape}")
    return a.astype("<f2").tobytes()


def encoding_from_bytes(b: bytes, dim: int | None = None) -> np.ndarray:
    """Inverse of :func:`encoding_to_bytes` -> [D] float32, re-normalised to unit length.

    ``dim``: expected size; a payload of another length raises ValueError.
    """
    if len(b) % 2:
        raise ValueError(f"encoding payload has odd length {len(b)} (float16 expected)")
    a = np.frombuffer(b, dtype="<f2").astype(np.float32)
    if dim is not None and a.size != dim:
        raise ValueError(f"encoding payload has {a.size} values, expected {dim}")
    n = float(np.linalg.norm(a))
    return a / n if n > 0 else a


# ---------------------------------------------------------------- registry

_REGISTRY: dict[str, Callable[..., KeyframeEncoder]] = {}


def register_encoder(name: str, factory: Callable[..., KeyframeEncoder]) -> None:
    """Register ``factory(**kw) -> KeyframeEncoder`` under ``name`` (replaces an existing one)."""
    _REGISTRY[name] = factory


def encoder_names() -> list[str]:
    """Registered encoder names."""
    return sorted(_REGISTRY)


def get_encoder(name: str = "vlad", **kw) -> KeyframeEncoder:
    """Build an encoder by registry name; unknown names raise KeyError listing the known ones.

    ``vlad``: ``path`` (artifact .npz; default the shipped one). ``netvlad``: ``path``
    (local state-dict file, required), ``device`` ("cpu"), ``num_clusters`` (64),
    ``max_side`` (640); the WPCA size is read from the file. Both accept ``device`` (vlad
    ignores it), so one config shape fits all. :func:`encoder_options` lists what each takes.
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown keyframe encoder {name!r}; known: {', '.join(encoder_names())}")
    try:
        return _REGISTRY[name](**kw)
    except TypeError as exc:  # an option the encoder does not take
        raise ValueError(f"keyframe encoder {name!r}: bad options {sorted(kw)} ({exc})") from None


def _vlad(**kw):
    from .encoder_vlad import VladEncoder

    kw.pop("device", None)   # numpy/OpenCV only
    return VladEncoder(**kw)


def _netvlad(**kw):
    from .encoder_netvlad import NetVladEncoder

    return NetVladEncoder(**kw)


def _constructor_options(module: str, cls: str, extra: tuple[str, ...] = ()):
    """For encoder_options(): the parameters of ``module.cls``'s constructor (and ``extra``,
    the options its factory takes itself), imported only when asked."""
    def options() -> set[str]:
        import importlib
        import inspect

        return set(inspect.signature(getattr(importlib.import_module(module, __package__), cls)).parameters) | set(extra)
    return options


# what encoder_options() reports for the built-in encoders (_vlad takes and drops "device")
_vlad.options = _constructor_options(".encoder_vlad", "VladEncoder", ("device",))
_netvlad.options = _constructor_options(".encoder_netvlad", "NetVladEncoder")


def encoder_options(name: str) -> set[str] | None:
    """The option names encoder ``name`` takes, or None when its factory does not say (a
    user-registered factory). A mission checks its ``models.encoder_options`` with it when it
    is read, so a typo fails there rather than when the agents start."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown keyframe encoder {name!r}; known: {', '.join(encoder_names())}")
    opts = getattr(_REGISTRY[name], "options", None)
    return None if opts is None else set(opts())


register_encoder("vlad", _vlad)
register_encoder("netvlad", _netvlad)
