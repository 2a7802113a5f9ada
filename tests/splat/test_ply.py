"""3DGS-layout PLY writing and reading."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import torch

from cgsim.splat.gaussian_map import GaussianMap
from cgsim.splat.ply import C0, PlyFormatError, attribute_names, decode_ply, encode_ply, read_ply, write_ply


def random_map(n: int = 40, seed: int = 0, k_rest: int = 0) -> GaussianMap:
    g = torch.Generator().manual_seed(seed)
    return GaussianMap(
        means=torch.randn(n, 3, generator=g) * 5,
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g) - 4,
        opacity_logits=torch.randn(n, generator=g) * 3,
        colors=torch.rand(n, 3, generator=g),
        sh_rest=torch.randn(n, k_rest, 3, generator=g) if k_rest else None,
    )


def assert_round_trip(a: GaussianMap, b: GaussianMap) -> None:
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh_rest"):
        va, vb = getattr(a, name), getattr(b, name)
        if va is None:
            assert vb is None
            continue
        assert torch.equal(va, vb), name  # bit-exact float32
    # Colours pass through f_dc = (rgb - 0.5) / C0 and back: one float32 rounding.
    torch.testing.assert_close(b.colors, a.colors, atol=6e-8, rtol=0)


@pytest.mark.parametrize("k_rest", [0, 3, 15])
def test_binary_round_trip_bit_exact(tmp_path, k_rest):
    m = random_map(k_rest=k_rest)
    p = tmp_path / "sub" / "map.ply"
    m.to_ply(p)
    back = GaussianMap.from_ply(p)
    assert_round_trip(m, back)
    # Saving what was loaded reproduces the file byte for byte (load/save cycles do not drift).
    write_ply(back, tmp_path / "again.ply")
    assert (tmp_path / "again.ply").read_bytes() == p.read_bytes()


def test_ascii_round_trip_bit_exact():
    m = random_map(k_rest=3, seed=1)
    assert_round_trip(m, decode_ply(encode_ply(m, binary=False)))


def test_empty_map_round_trip():
    assert len(decode_ply(encode_ply(GaussianMap.empty()))) == 0


def test_known_header_and_bytes():
    """One Gaussian, written out by hand from the 3DGS layout."""
    m = GaussianMap(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
                    torch.tensor([[-1.0, -2.0, -3.0]]), torch.tensor([0.5]), torch.tensor([[0.5, 1.0, 0.0]]),
                    torch.tensor([[[0.1, 0.2, 0.3]]]))  # K = 1: f_rest_0..2 = r, g, b of band 1
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
              + b"".join(b"property float " + n.encode() + b"\n" for n in
                         ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
                          "f_rest_0", "f_rest_1", "f_rest_2", "opacity", "scale_0", "scale_1", "scale_2",
                          "rot_0", "rot_1", "rot_2", "rot_3"])
              + b"end_header\n")
    values = [1, 2, 3, 0, 0, 0, 0.0, 0.5 / C0, -0.5 / C0, 0.1, 0.2, 0.3, 0.5, -1, -2, -3, 1, 0, 0, 0]
    expected = header + struct.pack("<20f", *values)
    assert encode_ply(m) == expected
    back = decode_ply(expected)
    torch.testing.assert_close(back.colors, m.colors, atol=1e-7, rtol=0)
    assert torch.equal(back.sh_rest, m.sh_rest)


def test_f_rest_is_channel_major_like_3dgs():
    # 3DGS keeps features_rest as [N, K, 3] and saves transpose(1, 2).flatten(1), so
    # f_rest_{c*K + k} = sh_rest[:, k, c].
    k = 3
    sh = torch.arange(k * 3, dtype=torch.float32).reshape(1, k, 3)
    m = GaussianMap(torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]]), torch.zeros(1, 3), torch.zeros(1),
                    torch.zeros(1, 3), sh)
    blob = encode_ply(m)
    body = np.frombuffer(blob[blob.index(b"end_header\n") + 11:], dtype="<f4")
    names = attribute_names(k)
    rest = [body[names.index(f"f_rest_{i}")] for i in range(3 * k)]
    assert rest == sh.transpose(1, 2).flatten(1)[0].tolist()


def test_agrees_with_plyfile_both_ways(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    m = random_map(k_rest=3, seed=2)
    # Written the way graphdeco's save_ply does it.
    names = attribute_names(3)
    arr = np.empty(len(m), dtype=[(n, "f4") for n in names])
    f_dc = ((m.colors.double().numpy() - 0.5) / C0).astype(np.float32)
    cols = np.concatenate([m.means.numpy(), np.zeros((len(m), 3), np.float32), f_dc,
                           m.sh_rest.transpose(1, 2).flatten(1).numpy(), m.opacity_logits.numpy()[:, None],
                           m.log_scales.numpy(), m.quats.numpy()], axis=1)
    arr[:] = list(map(tuple, cols))
    ref_path = tmp_path / "ref.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(arr, "vertex")]).write(str(ref_path))
    assert ref_path.read_bytes() == encode_ply(m)
    v = plyfile.PlyData.read(str(ref_path))["vertex"]
    assert [p.name for p in v.properties] == names
    assert_round_trip(m, read_ply(ref_path))


def _ascii(props: list[str], rows: list[str], extra_header: str = "", count: int | None = None) -> bytes:
    head = ["ply", "format ascii 1.0", "comment made by hand", extra_header,
            f"element vertex {len(rows) if count is None else count}"]
    head += [f"property {'double' if p == 'x' else 'float'} {p}" for p in props]
    head.append("end_header")
    return ("\n".join(h for h in head if h) + "\n" + "\n".join(rows) + "\n").encode()


# Without nx ny nz and f_rest, in a scrambled order, with a double and a preceding element.
MIN_PROPS = ["rot_3", "x", "y", "z", "opacity", "f_dc_2", "f_dc_1", "f_dc_0", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2"]


def test_reader_is_order_independent_and_tolerant():
    row = "0.25 1.5 -2 3 0.7 0 0 0 -1 -2 -3 1 0 0"
    blob = _ascii(MIN_PROPS, ["7", row], extra_header="element camera 1\nproperty int id")
    # The 'camera' element comes first in the file, its one row is "7".
    blob = blob.replace(b"element vertex 2", b"element vertex 1")
    m = decode_ply(blob)
    torch.testing.assert_close(m.means, torch.tensor([[1.5, -2.0, 3.0]]))
    torch.testing.assert_close(m.quats, torch.tensor([[1.0, 0.0, 0.0, 0.25]]))
    torch.testing.assert_close(m.colors, torch.full((1, 3), 0.5))
    assert m.sh_rest is None


def test_binary_big_endian_with_doubles():
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
             "rot_0", "rot_1", "rot_2", "rot_3"]
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 2\n"
              + "".join(f"property double {n}\n" for n in names) + "end_header\n").encode()
    vals = np.arange(28, dtype=">f8")
    m = decode_ply(header + vals.tobytes())
    torch.testing.assert_close(m.means, torch.tensor([[0.0, 1, 2], [14, 15, 16]]))
    torch.testing.assert_close(m.quats[1], torch.tensor([24.0, 25, 26, 27]))


@pytest.mark.parametrize("blob, match", [
    (b"hello world", "not a PLY"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n", "end_header"),
    (b"ply\nformat weird 1.0\nend_header\n", "unsupported format"),
    (b"ply\nformat ascii 1.0\nelement vertex -1\nend_header\n", "bad element"),
    (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty quad x\nend_header\n", "bad property"),
    (b"ply\nformat ascii 1.0\nelement face 0\nproperty float x\nend_header\n", "no 'vertex'"),
])
def test_malformed_headers(blob, match):
    with pytest.raises(PlyFormatError, match=match):
        decode_ply(blob, name="bad.ply")


def test_malformed_bodies(tmp_path):
    good = encode_ply(random_map(3))
    p = tmp_path / "cut.ply"
    p.write_bytes(good[:-5])
    with pytest.raises(PlyFormatError, match=r"cut\.ply: truncated"):
        read_ply(p)
    missing = _ascii([n for n in MIN_PROPS if n != "scale_1"], ["0 " * 13])
    with pytest.raises(PlyFormatError, match="scale_1"):
        decode_ply(missing)
    nan_row = "1 1 2 3 nan 0 0 0 0 0 0 1 0 0"
    with pytest.raises(PlyFormatError, match="'opacity' is not finite .* vertex 1"):
        decode_ply(_ascii(MIN_PROPS, ["1 " * 14, nan_row]))
    with pytest.raises(PlyFormatError, match="vertex 0 has 13 values, expected 14"):
        decode_ply(_ascii(MIN_PROPS, ["0 " * 13]))
    with pytest.raises(PlyFormatError, match="truncated: header declares 3 vertices"):
        decode_ply(_ascii(MIN_PROPS, ["0 " * 14], count=3))
    gaps = _ascii(MIN_PROPS + ["f_rest_0", "f_rest_2", "f_rest_3"], ["0 " * 17])
    with pytest.raises(PlyFormatError, match="f_rest"):
        decode_ply(gaps)
    with pytest.raises(PlyFormatError, match="nothing.ply: cannot read"):
        read_ply(tmp_path / "nothing.ply")
    assert issubclass(PlyFormatError, ValueError)


def test_files_carry_the_reference_loaders_degree_3_columns(tmp_path):
    """The reference loader (graphdeco-inria GaussianModel.load_ply) asserts
    len(f_rest_*) == 3 * (max_sh_degree + 1) ** 2 - 3 for its default degree 3: 45 columns,
    in the order of ``attribute_names(15)``. A map without SH is padded with zeros on disk and
    comes back without SH; one with SH keeps its own K."""
    m = random_map(n=7)
    m.to_ply(tmp_path / "a.ply")
    blob = (tmp_path / "a.ply").read_bytes()
    head = blob[:blob.index(b"end_header\n")].decode().splitlines()
    names = [ln.split()[-1] for ln in head if ln.startswith("property")]
    assert names == attribute_names(15) and len([n for n in names if n.startswith("f_rest_")]) == 3 * 4 ** 2 - 3
    body = np.frombuffer(blob[blob.index(b"end_header\n") + 11:], dtype="<f4").reshape(7, len(names))
    assert np.all(body[:, [names.index(f"f_rest_{i}") for i in range(45)]] == 0)
    back = GaussianMap.from_ply(tmp_path / "a.ply")
    assert back.sh_rest is None
    assert_round_trip(m, back)
    m3 = random_map(n=7, k_rest=3)
    m3.to_ply(tmp_path / "b.ply")
    assert GaussianMap.from_ply(tmp_path / "b.ply").sh_rest.shape == (7, 3, 3)
    # the unpadded form stays available, and a bad degree is named
    assert len(encode_ply(m)) < len(blob)
    with pytest.raises(ValueError, match="pad_sh_degree"):
        encode_ply(m, pad_sh_degree=7)
