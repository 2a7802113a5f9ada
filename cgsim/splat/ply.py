"""PLY files in the layout of the reference 3D Gaussian Splatting code (graphdeco-inria).

One ``vertex`` element, every property a little-endian float32, in this order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3K-1}
    opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

- ``x y z``: world-frame means, metres; ``nx ny nz``: zeros (3DGS writes them, nobody reads them).
- ``f_dc_c = (rgb_c - 0.5) / C0`` with ``C0 = 0.28209479177387814`` (the degree-0 SH basis), so
  viewers that evaluate SH show our view-independent colour.
- ``f_rest``: channel-major, like 3DGS's ``features_rest.transpose(1, 2).flatten(1)``:
  ``f_rest_{c*K + k} = sh_rest[:, k, c]``. cgsim's maps have view-independent colour; files
  get 45 zero ``f_rest`` columns (degree 3) anyway, because the reference loader asserts that
  count for its default degree, and all-zero ``f_rest`` reads back as no ``sh_rest``.
- ``opacity``: the logit; ``scale_i``: log standard deviation; ``rot_0..3``: quaternion w, x, y, z
  (cgsim's own order, so no conversion happens at this edge).

Why numpy instead of ``plyfile`` (which the reference uses): the writer is a header plus one
structured-array ``tobytes()`` and the reader needs strict, named errors for malformed input
that plyfile does not give; it also keeps ``plyfile`` out of cgsim's runtime dependencies.
The tests check byte-for-byte agreement with plyfile where it is installed.

Round trips are bit-exact for means, quats, log-scales, opacity logits and ``sh_rest``; colours go
through ``f_dc`` and come back within 6e-8 (measured max 1.9e-8; one float32 rounding), and
saving a loaded map reproduces the file byte for byte.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch

from cgsim.splat.gaussian_map import GaussianMap

#: Degree-0 real spherical-harmonic basis value, 1 / (2 sqrt(pi)).
C0 = 0.28209479177387814

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_REQUIRED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
_F_REST = re.compile(r"^f_rest_(\d+)$")


class PlyFormatError(ValueError):
    """A PLY file that is not a readable 3DGS Gaussian file; the message names file and problem."""


def attribute_names(k_rest: int) -> list[str]:
    """Vertex property names in the 3DGS order for ``k_rest`` extra SH coefficients per channel."""
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(3 * k_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


# ---------------------------------------------------------------------------- writing

def encode_ply(gmap: GaussianMap, binary: bool = True, pad_sh_degree: int | None = None) -> bytes:
    """The PLY file for ``gmap`` as bytes (binary little-endian float32, or ASCII with ``binary=False``).

    pad_sh_degree: a map without ``sh_rest`` is written with the ``f_rest_*`` columns of this
    SH degree, all zero (3: the 45 columns the reference loader expects by default). A map
    with ``sh_rest`` is written as it is. None: write exactly what the map holds."""
    g = gmap.detach().to("cpu")
    n = len(g)
    k = 0 if g.sh_rest is None else int(g.sh_rest.shape[1])
    if g.sh_rest is None and pad_sh_degree:
        if not (isinstance(pad_sh_degree, int) and 0 < pad_sh_degree <= 4):
            raise ValueError(f"encode_ply: pad_sh_degree must be an int in 1..4 or None, got {pad_sh_degree!r}")
        k = (pad_sh_degree + 1) ** 2 - 1
        g = GaussianMap(g.means, g.quats, g.log_scales, g.opacity_logits, g.colors, torch.zeros(n, k, 3))
    names = attribute_names(k)
    arr = np.empty(n, dtype=[(name, "<f4") for name in names])
    xyz = g.means.numpy()
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    arr["nx"] = arr["ny"] = arr["nz"] = 0.0
    # float64 arithmetic then one rounding to float32, so the reader's inverse lands within 1 ulp.
    f_dc = ((g.colors.numpy().astype(np.float64) - 0.5) / C0).astype(np.float32)
    for c in range(3):
        arr[f"f_dc_{c}"] = f_dc[:, c]
    if k:
        rest = g.sh_rest.numpy().transpose(0, 2, 1).reshape(n, 3 * k)  # channel-major, as 3DGS
        for i in range(3 * k):
            arr[f"f_rest_{i}"] = rest[:, i]
    arr["opacity"] = g.opacity_logits.numpy()
    for i in range(3):
        arr[f"scale_{i}"] = g.log_scales.numpy()[:, i]
    for i in range(4):
        arr[f"rot_{i}"] = g.quats.numpy()[:, i]

    fmt = "binary_little_endian" if binary else "ascii"
    header = [f"ply", f"format {fmt} 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        return head + arr.tobytes()
    # 9 significant digits identify a float32 uniquely, so ASCII round trips are bit-exact too.
    flat = arr.view("<f4").reshape(n, len(names)) if n else np.zeros((0, len(names)), np.float32)
    body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in flat.tolist())
    return head + body.encode("ascii")


def write_ply(gmap: GaussianMap, path: str | Path, binary: bool = True, pad_sh_degree: int | None = 3) -> None:
    """Write ``gmap`` to ``path`` (parent directories are created).

    A map without view-dependent colour (cgsim's own) gets zero ``f_rest_0..44`` by default, so
    the reference code's loader and viewers built for its default SH degree 3 open the file
    unchanged; :func:`decode_ply` reads all-zero ``f_rest`` back as no ``sh_rest``. The price
    is file size: 62 floats a Gaussian instead of 17."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_ply(gmap, binary=binary, pad_sh_degree=pad_sh_degree))


# ---------------------------------------------------------------------------- reading

def read_ply(path: str | Path) -> GaussianMap:
    """Read a 3DGS Gaussian PLY file. Raises :class:`PlyFormatError` naming ``path`` on bad input."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PlyFormatError(f"{path}: cannot read ({e})") from e
    return decode_ply(data, name=str(path))


def decode_ply(data: bytes, name: str = "<bytes>") -> GaussianMap:
    """Parse PLY bytes (ascii / binary little- or big-endian; property order free; float, double
    or integer properties; ``nx ny nz`` and ``f_rest_*`` optional)."""
    fmt, elements, body_start = _parse_header(data, name)
    props = _read_vertex(data, fmt, elements, body_start, name)
    n = len(next(iter(props.values()))) if props else 0

    col = lambda key: props[key]  # noqa: E731
    means = np.stack([col("x"), col("y"), col("z")], axis=1)
    f_dc = np.stack([col(f"f_dc_{c}") for c in range(3)], axis=1).astype(np.float64)
    colors = (f_dc * C0 + 0.5).astype(np.float32)
    opacity = col("opacity")
    log_scales = np.stack([col(f"scale_{i}") for i in range(3)], axis=1)
    quats = np.stack([col(f"rot_{i}") for i in range(4)], axis=1)

    rest_idx = sorted(int(m.group(1)) for p in props if (m := _F_REST.match(p)))
    sh_rest = None
    if rest_idx:
        if rest_idx != list(range(len(rest_idx))) or len(rest_idx) % 3:
            raise PlyFormatError(f"{name}: f_rest_* must be f_rest_0..f_rest_{{3K-1}} with no gaps, "
                                 f"got {len(rest_idx)} properties with indices {rest_idx[:4]}..{rest_idx[-1]}")
        k = len(rest_idx) // 3
        rest = np.stack([col(f"f_rest_{i}") for i in rest_idx], axis=1)
        # all zero: no view-dependent colour (what write_ply pads a map without sh_rest with)
        sh_rest = None if not np.any(rest) else rest.reshape(n, 3, k).transpose(0, 2, 1).copy()

    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return GaussianMap(t(means), t(quats), t(log_scales), t(opacity), t(colors),
                       None if sh_rest is None else t(sh_rest))


def _parse_header(data: bytes, name: str):
    """-> (format, [(element name, count, [(prop name, type or ('list', ct, it))])], body offset)."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise PlyFormatError(f"{name}: not a PLY file (does not start with 'ply')")
    m = re.search(rb"end_header\r?\n", data)
    if m is None:
        raise PlyFormatError(f"{name}: truncated header (no 'end_header' line)")
    try:
        lines = data[:m.start()].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError as e:
        raise PlyFormatError(f"{name}: header is not ASCII text") from e
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for lineno, line in enumerate(lines, start=2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) != 3 or tok[1] not in _FORMATS:
                raise PlyFormatError(f"{name}: header line {lineno}: unsupported format {line!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise PlyFormatError(f"{name}: header line {lineno}: bad element line {line!r} "
                                     "(expected 'element NAME COUNT' with COUNT >= 0)")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise PlyFormatError(f"{name}: header line {lineno}: property before any element")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise PlyFormatError(f"{name}: header line {lineno}: unknown type in {line!r}")
                elements[-1][2].append((tok[4], ("list", tok[2], tok[3])))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                if any(p == tok[2] for p, _ in elements[-1][2]):
                    raise PlyFormatError(f"{name}: header line {lineno}: duplicate property {tok[2]!r}")
                elements[-1][2].append((tok[2], tok[1]))
            else:
                raise PlyFormatError(f"{name}: header line {lineno}: bad property line {line!r}")
        else:
            raise PlyFormatError(f"{name}: header line {lineno}: unknown keyword {tok[0]!r}")
    if fmt is None:
        raise PlyFormatError(f"{name}: header has no 'format' line")
    return fmt, elements, m.end()


def _read_vertex(data: bytes, fmt: str, elements, offset: int, name: str) -> dict[str, np.ndarray]:
    """The ``vertex`` element's properties as float32 arrays, after validation."""
    vi = next((i for i, e in enumerate(elements) if e[0] == "vertex"), None)
    if vi is None:
        raise PlyFormatError(f"{name}: no 'vertex' element in the header")
    _, n, vprops = elements[vi]
    have = {p for p, _ in vprops}
    missing = [p for p in _REQUIRED if p not in have]
    if missing:
        raise PlyFormatError(f"{name}: vertex element lacks required properties {missing}")
    if any(isinstance(t, tuple) for _, t in vprops):
        raise PlyFormatError(f"{name}: vertex element has list properties; a Gaussian file has scalars only")

    if fmt == "ascii":
        text = data[offset:].decode("ascii", errors="replace").splitlines()
        text = [ln for ln in text if ln.strip()]
        # Each element instance is one line in ASCII PLY, list properties included.
        skip = sum(e[1] for e in elements[:vi])
        rows = text[skip:skip + n]
        if len(rows) < n:
            raise PlyFormatError(f"{name}: truncated: header declares {n} vertices, file has {len(rows)}")
        tokens = [r.split() for r in rows]
        for i, t in enumerate(tokens):
            if len(t) != len(vprops):
                raise PlyFormatError(f"{name}: vertex {i} has {len(t)} values, expected {len(vprops)}")
        try:
            table = np.array(tokens, dtype=np.float64).reshape(n, len(vprops))
        except ValueError as e:
            raise PlyFormatError(f"{name}: vertex data is not numeric ({e})") from e
        cols = {p: table[:, i] for i, (p, _) in enumerate(vprops)}
    else:
        endian = _FORMATS[fmt]
        for ename, count, eprops in elements[:vi]:
            if any(isinstance(t, tuple) for _, t in eprops):
                raise PlyFormatError(f"{name}: element {ename!r} before 'vertex' has list properties; "
                                     "cannot skip it in a binary file")
            offset += count * np.dtype([(p, endian + _PLY_TYPES[t]) for p, t in eprops]).itemsize
        dtype = np.dtype([(p, endian + _PLY_TYPES[t]) for p, t in vprops])
        need = offset + n * dtype.itemsize
        if len(data) < need:
            raise PlyFormatError(f"{name}: truncated: {n} vertices need {n * dtype.itemsize} bytes of "
                                 f"vertex data, file has {max(len(data) - offset, 0)}")
        arr = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
        cols = {p: arr[p] for p, _ in vprops}

    out = {}
    for p, _ in vprops:
        if p in _REQUIRED or _F_REST.match(p):
            v = np.asarray(cols[p])
            bad = ~np.isfinite(v.astype(np.float64))
            if bad.any():
                raise PlyFormatError(f"{name}: property {p!r} is not finite (NaN/inf) at vertex "
                                     f"{int(np.argmax(bad))}")
            out[p] = v.astype(np.float32)
    return out
