"""Message types of the agent <-> server protocol and their payload layouts.

Each message is a frozen, slotted dataclass with a 5-bit ``TYPE_ID`` (the header's type
field), ``encode() -> bytes`` (the payload, before fragmentation) and a ``decode(bytes)``
classmethod. Payload fields are little-endian; docs/protocol.md lists every layout.

Validation lives in ``__post_init__``, so a message that decodes is a message that could have
been constructed, and a local caller passing a NaN pose gets the same InvalidMessageError
(a ValueError) that a receiver would raise. Array-carrying messages use ``eq=False``: numpy
arrays have no single truth value, so field-wise comparison is the test's job.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import ClassVar, Union

import numpy as np

from cgsim.comms.codec import Reader, pack_string
from cgsim.comms.errors import InvalidMessageError, MalformedError, OversizedError, ProtocolError, UnknownTypeError
from cgsim.types import CameraIntrinsics

MiB = 1 << 20

# Bounds that keep every decoder's allocations proportional to bytes actually received.
MAX_NAME_BYTES = 64
MAX_VERSION_BYTES = 32
MAX_REASON_BYTES = 255
MAX_DESCRIPTOR_DIM = 32768  # raw NetVLAD (64 clusters x 512) is 32768
MAX_KEYFRAMES = 4096  # per submap
MAX_IMAGE_SIDE = 8192
MAX_ACK_BITMAP_BYTES = 1024  # 8192 fragments per Ack; keeps an Ack inside one datagram
DEFAULT_MAX_SUBMAP_BYTES = 256 * MiB

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _err(cls_name: str, field: str, what: str) -> InvalidMessageError:
    return InvalidMessageError(f"{cls_name}.{field}: {what}", field=field)


def _check_int(cls_name: str, field: str, value, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise _err(cls_name, field, f"expected an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _check_finite(cls_name: str, field: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _err(cls_name, field, f"expected a number, got {value!r}") from None
    if not np.isfinite(v):
        raise _err(cls_name, field, f"expected a finite number, got {v}")
    return v


def _check_intrinsics(cls_name: str, K: CameraIntrinsics) -> None:
    if not isinstance(K, CameraIntrinsics):
        raise _err(cls_name, "intrinsics", f"expected CameraIntrinsics, got {type(K).__name__}")
    _check_int(cls_name, "intrinsics.width", K.width, 1, MAX_IMAGE_SIDE)
    _check_int(cls_name, "intrinsics.height", K.height, 1, MAX_IMAGE_SIDE)
    for name in ("fx", "fy"):
        if _check_finite(cls_name, f"intrinsics.{name}", getattr(K, name)) <= 0:
            raise _err(cls_name, f"intrinsics.{name}", "expected a positive focal length")
    for name in ("cx", "cy"):
        _check_finite(cls_name, f"intrinsics.{name}", getattr(K, name))


_INTR = struct.Struct("<HHdddd")


def _pack_intrinsics(K: CameraIntrinsics) -> bytes:
    return _INTR.pack(K.width, K.height, K.fx, K.fy, K.cx, K.cy)


def _read_intrinsics(r: Reader) -> CameraIntrinsics:
    w, h = r.u16("intrinsics.width"), r.u16("intrinsics.height")
    fx, fy = r.finite_f64("intrinsics.fx"), r.finite_f64("intrinsics.fy")
    cx, cy = r.finite_f64("intrinsics.cx"), r.finite_f64("intrinsics.cy")
    return CameraIntrinsics(w, h, fx, fy, cx, cy)


def _image_format(cls_name: str, field: str, data: bytes) -> str:
    if not isinstance(data, (bytes, bytearray)):
        raise _err(cls_name, field, f"expected bytes, got {type(data).__name__}")
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    raise _err(cls_name, field, "expected JPEG (FF D8 FF) or PNG (89 'PNG') bytes")


def _as_array(cls_name: str, field: str, value, dtype, shape_desc: str, ndim: int) -> np.ndarray:
    arr = np.ascontiguousarray(value, dtype=dtype)
    if arr.ndim != ndim:
        raise _err(cls_name, field, f"expected shape {shape_desc}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise _err(cls_name, field, "contains NaN or inf")
    return arr


_REGISTRY: dict[int, type] = {}


def register(cls):
    """Class decorator: register a message class under its TYPE_ID (unique, 1..31)."""
    tid = cls.TYPE_ID
    if not 1 <= tid <= 31 or tid in _REGISTRY:
        raise RuntimeError(f"message type id {tid} for {cls.__name__} is out of range or taken")
    _REGISTRY[tid] = cls
    return cls


# --------------------------------------------------------------------------------------------
@register
@dataclass(frozen=True, slots=True)
class Init:
    """First message of an agent: who it is and what its camera looks like.

    Layout: name str8 | width u16 | height u16 | fx fy cx cy f64 | has_imu u8 (0/1) | version str8.
    """

    TYPE_ID: ClassVar[int] = 1
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 512

    agent_name: str
    intrinsics: CameraIntrinsics
    has_imu: bool
    software_version: str

    def __post_init__(self) -> None:
        if not isinstance(self.agent_name, str) or not self.agent_name:
            raise _err("Init", "agent_name", "expected a non-empty string")
        if not isinstance(self.software_version, str):
            raise _err("Init", "software_version", "expected a string")
        if not isinstance(self.has_imu, (bool, np.bool_)):
            raise _err("Init", "has_imu", f"expected bool, got {self.has_imu!r}")
        _check_intrinsics("Init", self.intrinsics)

    def encode(self) -> bytes:
        return b"".join([pack_string(self.agent_name, "Init.agent_name", MAX_NAME_BYTES),
                         _pack_intrinsics(self.intrinsics), bytes([1 if self.has_imu else 0]),
                         pack_string(self.software_version, "Init.software_version", MAX_VERSION_BYTES)])

    @classmethod
    def decode(cls, payload: bytes) -> "Init":
        r = Reader(payload, "Init")
        name = r.string("agent_name", MAX_NAME_BYTES)
        K = _read_intrinsics(r)
        imu = r.u8("has_imu")
        if imu > 1:
            raise MalformedError(f"Init.has_imu: expected 0 or 1, got {imu}", field="has_imu")
        version = r.string("software_version", MAX_VERSION_BYTES)
        r.expect_end()
        return cls(name, K, bool(imu), version)


# --------------------------------------------------------------------------------------------
QUANT_FLOAT16 = "float16"
QUANT_INT8 = "int8"
_QUANT_CODES = {QUANT_FLOAT16: 0, QUANT_INT8: 1}
_ENC_HEAD = struct.Struct("<BIdBH")


@register
@dataclass(frozen=True, slots=True, eq=False)
class KeyframeEncoding:
    """A keyframe's place-recognition descriptor (e.g. NetVLAD), relayed by the server.

    agent_id: the agent that made the keyframe (the header's sender is the server once it is
    relayed). descriptor [D] float32, L2-normalised on construction (cosine similarity is what
    receivers compute). quantization: "float16" (2 bytes/dim) or "int8" (1 byte/dim plus a
    float32 scale; about 0.4% error per component of a unit vector).

    Layout: agent u8 | keyframe_id u32 | timestamp f64 | quant u8 | D u16 | [scale f32 if int8]
    | D values (f16 or i8).
    """

    TYPE_ID: ClassVar[int] = 2
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 16 + 4 + 2 * MAX_DESCRIPTOR_DIM

    agent_id: int
    keyframe_id: int
    timestamp: float
    descriptor: np.ndarray
    quantization: str = QUANT_FLOAT16

    def __post_init__(self) -> None:
        _check_int("KeyframeEncoding", "agent_id", self.agent_id, 0, 255)
        _check_int("KeyframeEncoding", "keyframe_id", self.keyframe_id, 0, 0xFFFFFFFF)
        _check_finite("KeyframeEncoding", "timestamp", self.timestamp)
        if self.quantization not in _QUANT_CODES:
            raise _err("KeyframeEncoding", "quantization", f"expected one of {sorted(_QUANT_CODES)}")
        d = _as_array("KeyframeEncoding", "descriptor", self.descriptor, np.float32, "[D]", 1)
        if not 1 <= d.shape[0] <= MAX_DESCRIPTOR_DIM:
            raise _err("KeyframeEncoding", "descriptor", f"expected 1..{MAX_DESCRIPTOR_DIM} dims, got {d.shape[0]}")
        norm = float(np.linalg.norm(d.astype(np.float64)))  # float32 squares can overflow
        if norm == 0.0:
            raise _err("KeyframeEncoding", "descriptor", "is the zero vector (cannot be L2-normalised)")
        object.__setattr__(self, "descriptor", (d / norm).astype(np.float32))

    def encode(self) -> bytes:
        d = self.descriptor
        head = _ENC_HEAD.pack(self.agent_id, self.keyframe_id, self.timestamp,
                              _QUANT_CODES[self.quantization], d.shape[0])
        if self.quantization == QUANT_FLOAT16:
            return head + d.astype("<f2").tobytes()
        scale = float(np.max(np.abs(d))) / 127.0  # > 0: d is a unit vector
        q = np.clip(np.rint(d / scale), -127, 127).astype(np.int8)
        return head + struct.pack("<f", scale) + q.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> "KeyframeEncoding":
        r = Reader(payload, "KeyframeEncoding")
        agent, kf, t = r.u8("agent_id"), r.u32("keyframe_id"), r.finite_f64("timestamp")
        code, dim = r.u8("quantization"), r.u16("dim")
        if not 1 <= dim <= MAX_DESCRIPTOR_DIM:
            raise OversizedError(f"KeyframeEncoding.dim: expected 1..{MAX_DESCRIPTOR_DIM}, got {dim}", field="dim")
        if code == 0:
            d = r.array("<f2", dim, "descriptor").astype(np.float32)
            quant = QUANT_FLOAT16
        elif code == 1:
            scale = r.f32("scale")
            if not (np.isfinite(scale) and scale > 0):
                raise MalformedError(f"KeyframeEncoding.scale: expected a positive finite number, got {scale}",
                                     field="scale")
            # The direction does not depend on the (positive) scale, and skipping the multiply
            # means a hostile scale cannot overflow anything; it is validated all the same.
            d = r.array("<i1", dim, "descriptor").astype(np.float32)
            quant = QUANT_INT8
        else:
            raise MalformedError(f"KeyframeEncoding.quantization: expected 0 (float16) or 1 (int8), got {code}",
                                 field="quantization")
        r.expect_end()
        return cls(agent, kf, t, d, quant)


# --------------------------------------------------------------------------------------------
_POSE = struct.Struct("<II8d")  # submap_id, keyframe_id, timestamp, tx ty tz qw qx qy qz


@register
@dataclass(frozen=True, slots=True)
class PoseUpdate:
    """A refined keyframe pose inside its submap.

    T_submap_cam: 7 floats (tx, ty, tz, qw, qx, qy, qz), metres, quaternion scalar-first
    (docs/conventions.md); the quaternion is normalised on construction and must have a norm
    within 10% of 1 (anything further is a bug, not rounding).
    Layout: submap_id u32 | keyframe_id u32 | timestamp f64 | 7 x f64.
    """

    TYPE_ID: ClassVar[int] = 3
    RELIABLE: ClassVar[bool] = False  # a lost update is superseded by the next one
    MAX_SIZE: ClassVar[int] = 128

    submap_id: int
    keyframe_id: int
    timestamp: float
    T_submap_cam: tuple[float, float, float, float, float, float, float]

    def __post_init__(self) -> None:
        _check_int("PoseUpdate", "submap_id", self.submap_id, 0, 0xFFFFFFFF)
        _check_int("PoseUpdate", "keyframe_id", self.keyframe_id, 0, 0xFFFFFFFF)
        _check_finite("PoseUpdate", "timestamp", self.timestamp)
        # Plain Python, not numpy: this runs for every pose update and numpy's per-call
        # overhead on 7 numbers dominates the whole decode.
        try:
            v = [float(x) for x in self.T_submap_cam]
        except (TypeError, ValueError):
            raise _err("PoseUpdate", "T_submap_cam", "expected 7 numbers") from None
        if len(v) != 7 or not all(math.isfinite(x) for x in v):
            raise _err("PoseUpdate", "T_submap_cam", f"expected 7 finite numbers, got {len(v)}")
        qn = math.hypot(*v[3:])  # hypot does not overflow for large finite components
        if not 0.9 <= qn <= 1.1:
            raise _err("PoseUpdate", "T_submap_cam", f"quaternion norm {qn:.3g} is not ~1")
        v[3:] = [x / qn for x in v[3:]]
        object.__setattr__(self, "T_submap_cam", tuple(v))

    def encode(self) -> bytes:
        return _POSE.pack(self.submap_id, self.keyframe_id, self.timestamp, *self.T_submap_cam)

    @classmethod
    def decode(cls, payload: bytes) -> "PoseUpdate":
        if len(payload) != _POSE.size:
            raise MalformedError(f"PoseUpdate: expected {_POSE.size} bytes, got {len(payload)}", field="payload")
        s, k, t, *pose = _POSE.unpack(payload)
        return cls(s, k, t, tuple(pose))


# --------------------------------------------------------------------------------------------
_TRIG = struct.Struct("<BBIIf")


@register
@dataclass(frozen=True, slots=True)
class AlignmentTrigger:
    """An agent found that one of its keyframes matches a remote agent's keyframe.

    score: the matcher's similarity (finite; cosine similarity for NetVLAD, in [-1, 1]).
    Layout: agent u8 | remote_agent u8 | keyframe_id u32 | remote_keyframe_id u32 | score f32.
    """

    TYPE_ID: ClassVar[int] = 4
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 64

    agent_id: int
    keyframe_id: int
    remote_agent_id: int
    remote_keyframe_id: int
    score: float

    def __post_init__(self) -> None:
        _check_int("AlignmentTrigger", "agent_id", self.agent_id, 0, 255)
        _check_int("AlignmentTrigger", "remote_agent_id", self.remote_agent_id, 0, 255)
        _check_int("AlignmentTrigger", "keyframe_id", self.keyframe_id, 0, 0xFFFFFFFF)
        _check_int("AlignmentTrigger", "remote_keyframe_id", self.remote_keyframe_id, 0, 0xFFFFFFFF)
        _check_finite("AlignmentTrigger", "score", self.score)

    def encode(self) -> bytes:
        return _TRIG.pack(self.agent_id, self.remote_agent_id, self.keyframe_id, self.remote_keyframe_id, self.score)

    @classmethod
    def decode(cls, payload: bytes) -> "AlignmentTrigger":
        if len(payload) != _TRIG.size:
            raise MalformedError(f"AlignmentTrigger: expected {_TRIG.size} bytes, got {len(payload)}", field="payload")
        a, ra, k, rk, s = _TRIG.unpack(payload)
        return cls(a, k, ra, rk, s)


# --------------------------------------------------------------------------------------------
_SUBMAP_HEAD = struct.Struct("<BI")
_SUBMAP_COUNTS = struct.Struct("<HHI")


@register
@dataclass(frozen=True, slots=True, eq=False)
class Submap:
    """A finished submap: compact Gaussians plus the keyframes the server needs to align it.

    gaussians: opaque bytes from cgsim.splat.compact (validated there, not here).
    keyframe_images: K JPEG or PNG byte strings. keyframe_poses [K, 4, 4] float32
    T_submap_cam. keyframe_timestamps [K] float64 seconds. keyframe_encodings [K, D] float16
    (D may be 0 when the agent has no encoder).

    Layout (all lengths precede the data they describe, and their sum must equal the payload
    length exactly, checked before anything is sliced):
      agent u8 | submap_id u32 | intrinsics (u16 u16 4 x f64) | K u16 | D u16 | gaussians_len u32
      | K x image_len u32 | poses K*16 f32 | timestamps K f64 | encodings K*D f16
      | gaussians | images (concatenated in order).
    """

    TYPE_ID: ClassVar[int] = 5
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = DEFAULT_MAX_SUBMAP_BYTES

    agent_id: int
    submap_id: int
    gaussians: bytes
    keyframe_images: tuple[bytes, ...]
    keyframe_poses: np.ndarray
    keyframe_timestamps: np.ndarray
    intrinsics: CameraIntrinsics
    keyframe_encodings: np.ndarray

    def __post_init__(self) -> None:
        n = "Submap"
        _check_int(n, "agent_id", self.agent_id, 0, 255)
        _check_int(n, "submap_id", self.submap_id, 0, 0xFFFFFFFF)
        if not isinstance(self.gaussians, (bytes, bytearray)):
            raise _err(n, "gaussians", f"expected bytes, got {type(self.gaussians).__name__}")
        _check_intrinsics(n, self.intrinsics)
        images = tuple(self.keyframe_images)
        for i, img in enumerate(images):
            _image_format(n, f"keyframe_images[{i}]", img)
        k = len(images)
        if k > MAX_KEYFRAMES:
            raise _err(n, "keyframe_images", f"{k} keyframes > limit {MAX_KEYFRAMES}")
        poses = _as_array(n, "keyframe_poses", self.keyframe_poses, np.float32, "[K, 4, 4]", 3)
        if poses.shape != (k, 4, 4):
            raise _err(n, "keyframe_poses", f"expected shape ({k}, 4, 4), got {poses.shape}")
        if k and not np.allclose(poses[:, 3, :], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise _err(n, "keyframe_poses", "bottom rows must be [0, 0, 0, 1]")
        ts = _as_array(n, "keyframe_timestamps", self.keyframe_timestamps, np.float64, "[K]", 1)
        if ts.shape != (k,):
            raise _err(n, "keyframe_timestamps", f"expected shape ({k},), got {ts.shape}")
        enc = np.asarray(self.keyframe_encodings)
        if enc.ndim != 2 or enc.shape[0] != k:
            raise _err(n, "keyframe_encodings", f"expected shape ({k}, D), got {enc.shape}")
        enc = _as_array(n, "keyframe_encodings", enc, np.float16, "[K, D]", 2)
        if enc.shape[1] > MAX_DESCRIPTOR_DIM:
            raise _err(n, "keyframe_encodings", f"D={enc.shape[1]} > limit {MAX_DESCRIPTOR_DIM}")
        object.__setattr__(self, "gaussians", bytes(self.gaussians))
        object.__setattr__(self, "keyframe_images", tuple(bytes(i) for i in images))
        object.__setattr__(self, "keyframe_poses", poses)
        object.__setattr__(self, "keyframe_timestamps", ts)
        object.__setattr__(self, "keyframe_encodings", enc)

    def encode(self) -> bytes:
        k, d = self.keyframe_encodings.shape
        parts = [_SUBMAP_HEAD.pack(self.agent_id, self.submap_id), _pack_intrinsics(self.intrinsics),
                 _SUBMAP_COUNTS.pack(k, d, len(self.gaussians)),
                 np.array([len(i) for i in self.keyframe_images], dtype="<u4").tobytes(),
                 self.keyframe_poses.astype("<f4").tobytes(), self.keyframe_timestamps.astype("<f8").tobytes(),
                 self.keyframe_encodings.astype("<f2").tobytes(), self.gaussians, *self.keyframe_images]
        out = b"".join(parts)
        if len(out) > self.MAX_SIZE:
            raise _err("Submap", "payload", f"{len(out)} bytes > limit {self.MAX_SIZE}")
        return out

    @classmethod
    def decode(cls, payload: bytes) -> "Submap":
        r = Reader(payload, "Submap")
        agent, submap_id = r.u8("agent_id"), r.u32("submap_id")
        K = _read_intrinsics(r)
        k, d, glen = r.u16("K"), r.u16("D"), r.u32("gaussians_len")
        if k > MAX_KEYFRAMES:
            raise OversizedError(f"Submap.K: {k} > limit {MAX_KEYFRAMES}", field="K")
        if d > MAX_DESCRIPTOR_DIM:
            raise OversizedError(f"Submap.D: {d} > limit {MAX_DESCRIPTOR_DIM}", field="D")
        image_lens = r.array("<u4", k, "image_lens").astype(np.int64)
        fixed = k * 64 + k * 8 + k * d * 2
        declared = fixed + glen + int(image_lens.sum())
        if declared != r.remaining:
            cls_err = OversizedError if r.remaining > declared else MalformedError
            raise cls_err(f"Submap: sections declare {declared} bytes, payload has {r.remaining}",
                          field="section_lengths")
        poses = r.array("<f4", k * 16, "keyframe_poses").reshape(k, 4, 4)
        ts = r.array("<f8", k, "keyframe_timestamps")
        enc = r.array("<f2", k * d, "keyframe_encodings").reshape(k, d)
        gaussians = r.raw(glen, "gaussians")
        images = tuple(r.raw(int(n), f"keyframe_images[{i}]") for i, n in enumerate(image_lens))
        r.expect_end()
        return cls(agent, submap_id, gaussians, images, poses, ts, K, enc)


# --------------------------------------------------------------------------------------------
_IMG_CODES = {"jpeg": 0, "png": 1}


@register
@dataclass(frozen=True, slots=True)
class DepthRequest:
    """Ask the server to estimate depth for a keyframe image (JPEG or PNG bytes).

    Layout: keyframe_id u32 | format u8 (0 JPEG, 1 PNG; must match the magic) | len u32 | image.
    """

    TYPE_ID: ClassVar[int] = 6
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 32 * MiB

    keyframe_id: int
    image: bytes

    def __post_init__(self) -> None:
        _check_int("DepthRequest", "keyframe_id", self.keyframe_id, 0, 0xFFFFFFFF)
        _image_format("DepthRequest", "image", self.image)
        object.__setattr__(self, "image", bytes(self.image))

    @property
    def image_format(self) -> str:
        return "jpeg" if self.image.startswith(JPEG_MAGIC) else "png"

    def encode(self) -> bytes:
        return struct.pack("<IBI", self.keyframe_id, _IMG_CODES[self.image_format], len(self.image)) + self.image

    @classmethod
    def decode(cls, payload: bytes) -> "DepthRequest":
        r = Reader(payload, "DepthRequest")
        kf, fmt, n = r.u32("keyframe_id"), r.u8("format"), r.u32("image_len")
        if n != r.remaining:
            raise MalformedError(f"DepthRequest.image_len: declares {n}, payload has {r.remaining}", field="image_len")
        img = r.raw(n, "image")
        msg = cls(kf, img)
        if _IMG_CODES[msg.image_format] != fmt:
            raise MalformedError(f"DepthRequest.format: code {fmt} does not match the image magic", field="format")
        return msg


# --------------------------------------------------------------------------------------------
DEPTH_FLOAT16 = "float16"
DEPTH_UINT16_MM = "uint16_mm"
_DEPTH_CODES = {DEPTH_FLOAT16: 0, DEPTH_UINT16_MM: 1}
_DEPTH_HEAD = struct.Struct("<IHHBB")
_F16_MAX = 65504.0


@register
@dataclass(frozen=True, slots=True, eq=False)
class DepthReply:
    """Estimated z-depth for a keyframe.

    depth [H, W] float32 metres, 0 = unknown. depth_format: "float16" (metres; ~1/1000
    relative precision) or "uint16_mm" (1 mm steps, at most 65.535 m). confidence: None or
    [H, W] float32 in [0, 1], sent as uint8 (1/255 steps).
    Layout: keyframe_id u32 | H u16 | W u16 | format u8 | has_conf u8 | depth H*W x 2 bytes
    | [confidence H*W x u8].
    """

    TYPE_ID: ClassVar[int] = 7
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 12 + 3 * 4096 * 4096

    keyframe_id: int
    depth: np.ndarray
    confidence: np.ndarray | None = None
    depth_format: str = DEPTH_FLOAT16

    def __post_init__(self) -> None:
        n = "DepthReply"
        _check_int(n, "keyframe_id", self.keyframe_id, 0, 0xFFFFFFFF)
        if self.depth_format not in _DEPTH_CODES:
            raise _err(n, "depth_format", f"expected one of {sorted(_DEPTH_CODES)}")
        depth = _as_array(n, "depth", self.depth, np.float32, "[H, W]", 2)
        h, w = depth.shape
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
            raise _err(n, "depth", f"expected 1..{MAX_IMAGE_SIDE} pixels per side, got {depth.shape}")
        if h * w * 3 + 12 > self.MAX_SIZE:
            raise _err(n, "depth", f"{h}x{w} exceeds the message size limit")
        if depth.size and float(depth.min()) < 0:
            raise _err(n, "depth", "negative depth (0 means unknown)")
        limit = 65.535 if self.depth_format == DEPTH_UINT16_MM else _F16_MAX
        if depth.size and float(depth.max()) > limit:
            raise _err(n, "depth", f"max {float(depth.max()):.3g} m exceeds {limit} m for {self.depth_format}")
        object.__setattr__(self, "depth", depth)
        if self.confidence is not None:
            conf = _as_array(n, "confidence", self.confidence, np.float32, "[H, W]", 2)
            if conf.shape != depth.shape:
                raise _err(n, "confidence", f"expected shape {depth.shape}, got {conf.shape}")
            if conf.size and (float(conf.min()) < 0 or float(conf.max()) > 1):
                raise _err(n, "confidence", "values must lie in [0, 1]")
            object.__setattr__(self, "confidence", conf)

    def encode(self) -> bytes:
        h, w = self.depth.shape
        head = _DEPTH_HEAD.pack(self.keyframe_id, h, w, _DEPTH_CODES[self.depth_format],
                                0 if self.confidence is None else 1)
        if self.depth_format == DEPTH_FLOAT16:
            body = self.depth.astype("<f2").tobytes()
        else:
            body = np.rint(self.depth * 1000.0).astype("<u2").tobytes()
        conf = b"" if self.confidence is None else np.rint(self.confidence * 255.0).astype(np.uint8).tobytes()
        return head + body + conf

    @classmethod
    def decode(cls, payload: bytes) -> "DepthReply":
        r = Reader(payload, "DepthReply")
        kf, h, w, fmt, has_conf = (r.u32("keyframe_id"), r.u16("height"), r.u16("width"),
                                   r.u8("format"), r.u8("has_confidence"))
        if fmt > 1:
            raise MalformedError(f"DepthReply.format: expected 0 (float16) or 1 (uint16_mm), got {fmt}", field="format")
        if has_conf > 1:
            raise MalformedError(f"DepthReply.has_confidence: expected 0 or 1, got {has_conf}", field="has_confidence")
        expected = h * w * (3 if has_conf else 2)
        if expected != r.remaining:
            raise MalformedError(f"DepthReply: {h}x{w} needs {expected} bytes, payload has {r.remaining}",
                                 field="height/width")
        if fmt == 0:
            depth = r.array("<f2", h * w, "depth").astype(np.float32).reshape(h, w)
            if not np.all(np.isfinite(depth)):
                raise MalformedError("DepthReply.depth: contains NaN or inf", field="depth")
        else:
            depth = r.array("<u2", h * w, "depth").astype(np.float32).reshape(h, w) / np.float32(1000.0)
        conf = None
        if has_conf:
            conf = r.array("u1", h * w, "confidence").astype(np.float32).reshape(h, w) / np.float32(255.0)
        return cls(kf, depth, conf, DEPTH_FLOAT16 if fmt == 0 else DEPTH_UINT16_MM)


# --------------------------------------------------------------------------------------------
_ACK_HEAD = struct.Struct("<IIIIBH")
ACK_FLAG_QUERY_REPLY = 0x01


@register
@dataclass(frozen=True, slots=True)
class Ack:
    """Which fragments of one message the receiver holds (selective-repeat acknowledgement).

    Every fragment index < cumulative is held. bitmap bit i (byte i // 8, least significant bit
    first) says whether fragment base + i is held; at most MAX_ACK_BITMAP_BYTES so an Ack is a
    single datagram. complete <=> cumulative == fragment_count. query_reply marks the last Ack
    answering a TransferQuery, so a resuming sender can tell it from stale acks still in flight.
    Layout: message_id u32 | fragment_count u32 | cumulative u32 | base u32 | flags u8
    (bit 0: query_reply) | nbytes u16 | bitmap.
    """

    TYPE_ID: ClassVar[int] = 8
    RELIABLE: ClassVar[bool] = False  # acks are never acked; the next one supersedes
    MAX_SIZE: ClassVar[int] = _ACK_HEAD.size + MAX_ACK_BITMAP_BYTES

    message_id: int
    fragment_count: int
    cumulative: int
    base: int = 0
    bitmap: bytes = b""
    query_reply: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.query_reply, (bool, np.bool_)):
            raise _err("Ack", "query_reply", f"expected bool, got {self.query_reply!r}")
        _check_int("Ack", "message_id", self.message_id, 0, 0xFFFFFFFF)
        _check_int("Ack", "fragment_count", self.fragment_count, 1, 0xFFFFFFFF)
        _check_int("Ack", "cumulative", self.cumulative, 0, self.fragment_count)
        _check_int("Ack", "base", self.base, 0, self.fragment_count)
        if not isinstance(self.bitmap, (bytes, bytearray)) or len(self.bitmap) > MAX_ACK_BITMAP_BYTES:
            raise _err("Ack", "bitmap", f"expected at most {MAX_ACK_BITMAP_BYTES} bytes")
        if len(self.bitmap) > (self.fragment_count - self.base + 7) // 8:
            raise _err("Ack", "bitmap", "extends past fragment_count")
        object.__setattr__(self, "bitmap", bytes(self.bitmap))

    @property
    def complete(self) -> bool:
        return self.cumulative == self.fragment_count

    def held_indices(self) -> np.ndarray:
        """Fragment indices the bitmap marks as held (not including those below cumulative)."""
        if not self.bitmap:
            return np.zeros(0, dtype=np.int64)
        bits = np.unpackbits(np.frombuffer(self.bitmap, dtype=np.uint8), bitorder="little")
        idx = np.flatnonzero(bits).astype(np.int64) + self.base
        return idx[idx < self.fragment_count]

    def encode(self) -> bytes:
        return _ACK_HEAD.pack(self.message_id, self.fragment_count, self.cumulative, self.base,
                              ACK_FLAG_QUERY_REPLY if self.query_reply else 0, len(self.bitmap)) + self.bitmap

    @classmethod
    def decode(cls, payload: bytes) -> "Ack":
        r = Reader(payload, "Ack")
        mid, count, cum, base = r.u32("message_id"), r.u32("fragment_count"), r.u32("cumulative"), r.u32("base")
        flags, nb = r.u8("flags"), r.u16("nbytes")
        if flags & ~ACK_FLAG_QUERY_REPLY:
            raise MalformedError(f"Ack.flags: unknown bits in {flags:#04x}", field="flags")
        if nb > MAX_ACK_BITMAP_BYTES:
            raise OversizedError(f"Ack.nbytes: {nb} > limit {MAX_ACK_BITMAP_BYTES}", field="nbytes")
        bitmap = r.raw(nb, "bitmap")
        r.expect_end()
        return cls(mid, count, cum, base, bitmap, bool(flags & ACK_FLAG_QUERY_REPLY))


@register
@dataclass(frozen=True, slots=True)
class Bye:
    """The sender leaves the mission. Layout: reason str8."""

    TYPE_ID: ClassVar[int] = 9
    RELIABLE: ClassVar[bool] = True
    MAX_SIZE: ClassVar[int] = 1 + MAX_REASON_BYTES

    reason: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.reason, str):
            raise _err("Bye", "reason", "expected a string")

    def encode(self) -> bytes:
        return pack_string(self.reason, "Bye.reason", MAX_REASON_BYTES)

    @classmethod
    def decode(cls, payload: bytes) -> "Bye":
        r = Reader(payload, "Bye")
        reason = r.string("reason", MAX_REASON_BYTES)
        r.expect_end()
        return cls(reason)


# A Bye from the server to an agent ends that agent's session (docs/protocol.md, "Refusals").
# Its reason is "<kind>: <one line for the user>", kind one of these, so a client can act on it.
REFUSAL_ID_IN_USE = "id-in-use"
REFUSAL_ID_STALE = "id-stale"
REFUSAL_SUBMAP_CONFLICT = "submap-conflict"


@register
@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Liveness ping carrying the sender's clock (seconds). Layout: timestamp f64."""

    TYPE_ID: ClassVar[int] = 10
    RELIABLE: ClassVar[bool] = False
    MAX_SIZE: ClassVar[int] = 8

    timestamp: float

    def __post_init__(self) -> None:
        _check_finite("Heartbeat", "timestamp", self.timestamp)

    def encode(self) -> bytes:
        return struct.pack("<d", self.timestamp)

    @classmethod
    def decode(cls, payload: bytes) -> "Heartbeat":
        if len(payload) != 8:
            raise MalformedError(f"Heartbeat: expected 8 bytes, got {len(payload)}", field="payload")
        return cls(struct.unpack("<d", payload)[0])


@register
@dataclass(frozen=True, slots=True)
class TransferQuery:
    """A (re)starting sender asks which fragments of ``message_id`` the receiver already holds.

    The receiver answers with one or more Acks, so a resumed upload skips what arrived before
    a disconnect. msg_type: the type of the message being resumed (must match the receiver's
    partial state). Layout: message_id u32 | fragment_count u32 | msg_type u8.
    """

    TYPE_ID: ClassVar[int] = 11
    RELIABLE: ClassVar[bool] = False  # the sender retries the query itself
    MAX_SIZE: ClassVar[int] = 9

    message_id: int
    fragment_count: int
    msg_type: int

    def __post_init__(self) -> None:
        _check_int("TransferQuery", "message_id", self.message_id, 0, 0xFFFFFFFF)
        _check_int("TransferQuery", "fragment_count", self.fragment_count, 1, 0xFFFFFFFF)
        _check_int("TransferQuery", "msg_type", self.msg_type, 1, 31)

    def encode(self) -> bytes:
        return struct.pack("<IIB", self.message_id, self.fragment_count, self.msg_type)

    @classmethod
    def decode(cls, payload: bytes) -> "TransferQuery":
        if len(payload) != 9:
            raise MalformedError(f"TransferQuery: expected 9 bytes, got {len(payload)}", field="payload")
        return cls(*struct.unpack("<IIB", payload))


Message = Union[Init, KeyframeEncoding, PoseUpdate, AlignmentTrigger, Submap, DepthRequest, DepthReply,
                Ack, Bye, Heartbeat, TransferQuery]


def message_class(type_id: int) -> type:
    """The registered class for a 5-bit type id; UnknownTypeError if none."""
    try:
        return _REGISTRY[type_id]
    except KeyError:
        raise UnknownTypeError(f"type: no message registered for id {type_id}", field="type") from None


def registered_types() -> dict[int, type]:
    """A copy of the type id -> class registry."""
    return dict(_REGISTRY)


def max_message_size(type_id: int) -> int:
    """Largest payload a message of this type may have (bounds reassembly before it starts)."""
    return message_class(type_id).MAX_SIZE


def encode_message(msg) -> tuple[int, bytes]:
    """(type id, payload bytes) of a registered message instance."""
    cls = type(msg)
    if _REGISTRY.get(getattr(cls, "TYPE_ID", None)) is not cls:
        raise TypeError(f"{cls.__name__} is not a registered message type")
    return cls.TYPE_ID, msg.encode()


def decode_message(type_id: int, payload: bytes):
    """Decode a payload of the given type. Raises only ProtocolError subclasses.

    The per-class decoders bound and check every field themselves; the except clause is a
    safety net so that a decoder bug turns into a counted bad packet, not a dead server.
    """
    cls = message_class(type_id)
    if len(payload) > cls.MAX_SIZE:
        raise OversizedError(f"{cls.__name__}: {len(payload)} bytes > limit {cls.MAX_SIZE}", field="payload")
    try:
        return cls.decode(payload)
    except ProtocolError:
        raise
    except (ValueError, TypeError, struct.error, OverflowError, IndexError, MemoryError) as exc:
        raise MalformedError(f"{cls.__name__}: undecodable payload ({type(exc).__name__}: {exc})") from exc
