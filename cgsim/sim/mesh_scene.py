"""Bring-your-own geometry: triangle meshes -> MuJoCo assets, and ground truth from meshes.

Three jobs, all in the world frame (z up, metres):

* :func:`load_mesh_file` reads OBJ / GLB / glTF / PLY through ``trimesh`` into a list of
  :class:`MeshPart` (world-frame triangles + how they are coloured), with clear errors for
  unreadable files and missing texture images.
* :func:`parts_to_mjcf` turns parts into in-memory MuJoCo assets: one OBJ per part
  (``v``/``vt``/``f a/a b/b c/c``, per-vertex texcoords) and one PNG per texture, for
  ``mujoco.MjModel.from_xml_string(xml, assets=...)``. Vertex or face colours are **baked
  into a texture atlas**: every face gets its own 4x4-texel cell filled with the mean
  colour of its vertices, and all three corners of the face map to the cell centre. That
  keeps one geom per part (MuJoCo's draw cost is per geom) at the price of per-face flat
  colour (gradients inside one face are lost; scanned meshes are dense enough for that).
* :func:`navmap_from_mesh` derives walkable free space from any triangle soup: slice the
  geometry to the camera height band, rasterise what is left into occupied cells, require
  a floor under every free cell, inflate by the margin, keep the largest connected free
  component (preferring components that do not touch the grid border, i.e. the inside of
  a closed room rather than the outside of it), and place "rooms" at well-separated maxima
  of the free-space distance transform so the ``room-tour`` profile works on any mesh.

:func:`mesh_from_mjmodel` gives the ground-truth ``trimesh`` of any compiled MuJoCo model
(planes, boxes, spheres, capsules, ellipsoids, cylinders and meshes).
"""

from __future__ import annotations

import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .navmap import NavMap

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
_CELL = 4  # texels per face cell side in baked colour atlases


class MeshSceneError(ValueError):
    """A user mesh or MJCF scene cannot be turned into a usable world (the message names
    the file and what was expected)."""


@dataclass
class MeshPart:
    """One drawable piece of a user mesh, already in the world frame.

    vertices [V, 3] m, faces [F, 3] int. Exactly one colouring: ``uv`` [V, 2] (OBJ
    convention, v up) with ``image`` uint8 [H, W, 3]; or ``rgb`` (r, g, b) in [0, 1].
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    image: np.ndarray | None = None
    rgb: tuple[float, float, float] = (0.7, 0.7, 0.7)


# --------------------------------------------------------------------------- reading

def _check_referenced_textures(path: Path) -> None:
    """Raise if an OBJ's .mtl or a .gltf names an image file that is not there (trimesh
    would silently drop it and the scene would render untextured)."""
    suffix = path.suffix.lower()
    missing: list[str] = []
    if suffix == ".obj":
        text = path.read_text(errors="replace")
        for mtl in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
            mpath = path.parent / mtl
            if not mpath.exists():
                missing.append(str(mpath))
                continue
            for line in mpath.read_text(errors="replace").splitlines():
                parts = line.strip().split()
                if parts and parts[0].lower() in ("map_kd", "map_ka") and len(parts) > 1:
                    img = path.parent / parts[-1]
                    if not img.exists():
                        missing.append(str(img))
    elif suffix == ".gltf":
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise MeshSceneError(f"{path}: not a readable glTF JSON file ({e})") from e
        for im in doc.get("images", []):
            uri = im.get("uri")
            if uri and not uri.startswith("data:") and not (path.parent / uri).exists():
                missing.append(str(path.parent / uri))
    if missing:
        raise MeshSceneError(f"{path}: missing texture/material file(s): {', '.join(missing)}")


def _image_of(material) -> np.ndarray | None:
    img = getattr(material, "image", None)
    if img is None and hasattr(material, "baseColorTexture"):
        img = material.baseColorTexture
    if img is None:
        return None
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


def _colour_of(material) -> tuple[float, float, float]:
    for attr in ("baseColorFactor", "main_color", "diffuse"):
        c = getattr(material, attr, None)
        if c is not None:
            c = np.asarray(c, dtype=np.float64).reshape(-1)
            if c.size >= 3:
                c = c[:3] / (255.0 if c.max() > 1.0 else 1.0)
                return tuple(float(v) for v in c)
    return (0.7, 0.7, 0.7)


def _part_from_trimesh(name: str, m) -> MeshPart:
    """Convert a trimesh.Trimesh (world frame) and its visuals into a :class:`MeshPart`."""
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.int64)
    vis = m.visual
    kind = getattr(vis, "kind", None)
    if kind == "texture":
        uv = getattr(vis, "uv", None)
        img = _image_of(vis.material)
        if uv is not None and img is not None and len(uv) == len(v):
            return MeshPart(name, v, f, uv=np.asarray(uv, dtype=np.float64), image=img)
        return MeshPart(name, v, f, rgb=_colour_of(vis.material))
    if kind in ("vertex", "face"):
        if kind == "vertex":
            vc = np.asarray(vis.vertex_colors, dtype=np.float64)[:, :3]
            fc = vc[f].mean(axis=1)
        else:
            fc = np.asarray(vis.face_colors, dtype=np.float64)[:, :3]
        return _bake_face_colours(name, v, f, fc.astype(np.uint8) if fc.max() > 1.0 else (fc * 255).astype(np.uint8))
    mat = getattr(vis, "material", None)
    return MeshPart(name, v, f, rgb=_colour_of(mat) if mat is not None else (0.7, 0.7, 0.7))


def _bake_face_colours(name: str, v: np.ndarray, f: np.ndarray, face_rgb: np.ndarray) -> MeshPart:
    """Per-face colours [F, 3] uint8 -> atlas texture; vertices are un-shared per face."""
    n = len(f)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    if max(rows, cols) * _CELL > 16384:
        raise MeshSceneError(f"{name}: {n} coloured faces are too many to bake into one texture")
    img = np.zeros((rows * _CELL, cols * _CELL, 3), np.uint8)
    k = np.arange(n)
    r, c = k // cols, k % cols
    cells = np.zeros((rows, cols, 3), np.uint8)
    cells[r, c] = face_rgb
    img[:] = np.repeat(np.repeat(cells, _CELL, 0), _CELL, 1)
    uv_face = np.stack([(c + 0.5) / cols, 1.0 - (r + 0.5) / rows], axis=1)  # OBJ: v up
    verts = v[f].reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)
    return MeshPart(name, verts, faces, uv=np.repeat(uv_face, 3, axis=0), image=img)


def load_mesh_file(path: str | Path, up: str | None = None, scale: float = 1.0) -> list[MeshPart]:
    """Read a mesh file into world-frame parts.

    up: which file axis is "up" ("z" or "y"); default "y" for glTF/GLB (the glTF spec is
    y-up) and "z" for everything else. scale: multiplies coordinates (file units -> m).
    Raises :class:`MeshSceneError` (unreadable, empty, missing textures) or FileNotFoundError.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such mesh file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshSceneError(f"{path}: unsupported mesh format {suffix!r}; expected one of {MESH_SUFFIXES}")
    _check_referenced_textures(path)
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:  # trimesh raises many types for malformed files
        raise MeshSceneError(f"{path}: could not read the mesh ({type(e).__name__}: {e})") from e
    up = up or ("y" if suffix in (".glb", ".gltf") else "z")
    if up not in ("y", "z"):
        raise MeshSceneError(f"{path}: up axis must be 'y' or 'z', got {up!r}")
    T_fix = np.eye(4)
    if up == "y":  # y-up file -> z-up world: +90 deg about x
        T_fix[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    T_fix[:3, :3] *= float(scale)
    parts: list[MeshPart] = []
    for node in loaded.graph.nodes_geometry:
        T, geom_name = loaded.graph[node]
        g = loaded.geometry[geom_name]
        if not hasattr(g, "faces") or len(g.faces) == 0:
            continue  # point clouds, paths
        g = g.copy()
        g.apply_transform(T_fix @ T)
        parts.append(_part_from_trimesh(f"part{len(parts):03d}", g))
    if not parts:
        raise MeshSceneError(f"{path}: the file holds no triangles")
    return parts


# --------------------------------------------------------------------------- MJCF assets

def _obj_bytes(part: MeshPart) -> bytes:
    buf = io.StringIO()
    np.savetxt(buf, part.vertices, fmt="v %.7g %.7g %.7g")
    if part.uv is not None:
        np.savetxt(buf, part.uv, fmt="vt %.7g %.7g")
        idx = part.faces + 1
        np.savetxt(buf, np.repeat(idx, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    else:
        np.savetxt(buf, part.faces + 1, fmt="f %d %d %d")
    return buf.getvalue().encode()


def parts_to_mjcf(parts: list[MeshPart], prefix: str = "user") -> tuple[str, str, dict[str, bytes]]:
    """(asset_xml, body_xml, assets) for the parts: OBJ meshes and PNG textures in memory."""
    from .textures import encode_png

    assets: dict[str, bytes] = {}
    asset_lines, body_lines = [], []
    for k, p in enumerate(parts):
        # drop degenerate faces: MuJoCo rejects meshes with zero-area faces in some cases
        a = p.vertices[p.faces]
        area = np.linalg.norm(np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), axis=1)
        if not np.any(area > 1e-12):
            continue
        p = MeshPart(p.name, p.vertices, p.faces[area > 1e-12], p.uv, p.image, p.rgb)
        mesh = f"{prefix}_mesh{k:03d}"
        assets[f"{mesh}.obj"] = _obj_bytes(p)
        asset_lines.append(f'    <mesh name="{mesh}" file="{mesh}.obj" inertia="shell"/>')
        if p.image is not None:
            tex = f"{prefix}_tex{k:03d}"
            assets[f"{tex}.png"] = encode_png(p.image)
            asset_lines.append(f'    <texture name="{tex}" type="2d" file="{tex}.png"/>')
            asset_lines.append(f'    <material name="{prefix}_mat{k:03d}" texture="{tex}" specular="0.05" '
                               f'shininess="0.1" reflectance="0"/>')
        else:
            r, g, b = p.rgb
            asset_lines.append(f'    <material name="{prefix}_mat{k:03d}" rgba="{r:.4g} {g:.4g} {b:.4g} 1" '
                               f'specular="0.05" shininess="0.1" reflectance="0"/>')
        body_lines.append(f'    <geom name="{prefix}_geom{k:03d}" type="mesh" mesh="{mesh}" '
                          f'material="{prefix}_mat{k:03d}" contype="0" conaffinity="0"/>')
    if not body_lines:
        raise MeshSceneError("the mesh has only degenerate (zero-area) faces")
    return "\n".join(asset_lines), "\n".join(body_lines), assets


def parts_to_trimesh(parts: list[MeshPart]):
    """All parts as one plain ``trimesh.Trimesh`` (no visuals), world frame."""
    import trimesh

    return trimesh.util.concatenate([trimesh.Trimesh(p.vertices, p.faces, process=False) for p in parts])


# --------------------------------------------------------------------------- ground truth

def mesh_from_mjmodel(model, skip_invisible: bool = True):
    """``trimesh.Trimesh`` of every geom of a compiled model in world coordinates (m).

    Planes become finite quads of their half sizes (an infinite plane, size 0, becomes
    a 100 x 100 m quad). Geoms with rgba alpha 0 are skipped when ``skip_invisible``.
    """
    import mujoco
    import trimesh

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    G = mujoco.mjtGeom
    parts = []
    for g in range(model.ngeom):
        if skip_invisible and model.geom_rgba[g, 3] == 0 and model.geom_matid[g] < 0:
            continue
        t, s = int(model.geom_type[g]), model.geom_size[g]
        if t == G.mjGEOM_PLANE:
            hx, hy = (s[0] or 50.0), (s[1] or 50.0)
            m = trimesh.Trimesh([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], [[0, 1, 2], [0, 2, 3]])
        elif t == G.mjGEOM_BOX:
            m = trimesh.creation.box(extents=2 * s)
        elif t == G.mjGEOM_SPHERE:
            m = trimesh.creation.icosphere(subdivisions=2, radius=s[0])
        elif t == G.mjGEOM_CAPSULE:
            m = trimesh.creation.capsule(height=2 * s[1], radius=s[0])
        elif t == G.mjGEOM_ELLIPSOID:
            m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
            m.vertices = m.vertices * s
        elif t == G.mjGEOM_CYLINDER:
            m = trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=32)
        elif t == G.mjGEOM_MESH:
            mid = int(model.geom_dataid[g])
            va, vn = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            fa, fn = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
            m = trimesh.Trimesh(model.mesh_vert[va:va + vn].astype(np.float64),
                                model.mesh_face[fa:fa + fn].astype(np.int64), process=False)
        else:
            continue  # heightfields, SDFs: not handled
        T = np.eye(4)
        T[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = data.geom_xpos[g]
        m.apply_transform(T)
        parts.append(m)
    if not parts:
        raise MeshSceneError("the model has no geoms to build a ground-truth mesh from")
    return trimesh.util.concatenate(parts)


def floor_height(mesh, up_normal: float = 0.7) -> float | None:
    """z (m) of the floor: area-weighted median height of upward-facing triangles in the
    lowest 30 cm of the mesh; None if there are none."""
    zmin = float(mesh.bounds[0, 2])
    n = mesh.face_normals
    zc = mesh.triangles_center[:, 2]
    sel = (n[:, 2] > up_normal) & (zc < zmin + 0.3)
    if not np.any(sel):
        return None
    order = np.argsort(zc[sel])
    w = np.cumsum(mesh.area_faces[sel][order])
    return float(zc[sel][order][np.searchsorted(w, 0.5 * w[-1])])


def floor_coverage(mesh, floor_z: float | None, resolution: float = 0.1) -> float:
    """Fraction of the mesh's xy bounding box that has upward-facing geometry within
    15 cm of ``floor_z`` (0 when floor_z is None)."""
    if floor_z is None:
        return 0.0
    (xmin, ymin, _), (xmax, ymax, _) = mesh.bounds
    grid = _Grid(xmin, ymin, xmax, ymax, resolution, pad=0)
    sup = grid.fill(_floor_triangles(mesh, floor_z))
    return float(sup.mean())


def _floor_triangles(mesh, floor_z: float, up_normal: float = 0.5) -> np.ndarray:
    tri = mesh.triangles
    sel = (mesh.face_normals[:, 2] > up_normal) & (np.abs(tri[:, :, 2] - floor_z).max(axis=1) < 0.15)
    return tri[sel]


class _Grid:
    """A raster over [xmin, xmax] x [ymin, ymax] with ``pad`` extra cells on every side."""

    def __init__(self, xmin, ymin, xmax, ymax, res, pad=2):
        self.res = float(res)
        self.x0, self.y0 = xmin - pad * res, ymin - pad * res
        self.nx = int(math.ceil((xmax - xmin) / res)) + 2 * pad
        self.ny = int(math.ceil((ymax - ymin) / res)) + 2 * pad

    def fill(self, polys) -> np.ndarray:
        """bool [ny, nx]: cells touched by the xy projections of convex polygons (an array
        [T, P, 3] or a list of [P_k, 3]); edges are drawn too, so vertical faces that
        project to segments are marked."""
        import cv2

        img = np.zeros((self.ny, self.nx), np.uint8)
        if len(polys) == 0:
            return img.astype(bool)
        pix = [np.round(((np.asarray(p)[:, :2] - [self.x0, self.y0]) / self.res - 0.5) * 16.0).astype(np.int32)
               for p in polys]
        for p in pix:
            cv2.fillConvexPoly(img, p, 1, lineType=cv2.LINE_8, shift=4)
        cv2.polylines(img, pix, True, 1, lineType=cv2.LINE_8, shift=4)
        return img > 0


def _clip_halfspace(poly: np.ndarray, z: float, keep_above: bool) -> np.ndarray:
    """Sutherland-Hodgman: the part of a convex polygon [P, 3] with z >= z (or <= z)."""
    out = []
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        ia = (a[2] >= z) if keep_above else (a[2] <= z)
        ib = (b[2] >= z) if keep_above else (b[2] <= z)
        if ia:
            out.append(a)
        if ia != ib:
            t = (z - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


def _band_polygons(mesh, lo: float, hi: float) -> list[np.ndarray]:
    """Pieces of the mesh's triangles inside lo <= z <= hi, as convex polygons [P, 3]
    (whole triangles where they lie inside; clipped ones otherwise)."""
    tri = np.asarray(mesh.triangles)
    zmin, zmax = tri[:, :, 2].min(1), tri[:, :, 2].max(1)
    inside = (zmin >= lo) & (zmax <= hi)
    crossing = (zmax >= lo) & (zmin <= hi) & ~inside
    out = list(tri[inside])
    for t in tri[crossing]:
        p = _clip_halfspace(t, lo, True)
        if len(p) >= 2:
            p = _clip_halfspace(p, hi, False)
        if len(p) >= 2:
            out.append(p)
    return out


#: Largest free-space grid navmap_from_mesh builds (~20 bytes a cell while it works): a
#: 250 x 250 m footprint at 5 cm; the built-in hall (24 x 34 m) is 0.33 M cells.
MAX_NAVMAP_CELLS = 25_000_000


def navmap_from_mesh(mesh, resolution: float = 0.05, margin: float = 0.35,
                     band: tuple[float, float] = (0.3, 2.0), camera_height: float = 1.4,
                     n_rooms: int = 6, room_separation: float = 2.0, name: str = "mesh") -> NavMap:
    """Free space of any triangle mesh (world frame, z up, metres) as a :class:`NavMap`.

    band and camera_height are relative to the floor (found by :func:`floor_height`), and
    the band top is capped 5 cm under the top of the mesh (low ceilings). A cell is free
    when (1) there is a floor under it, (2) no geometry inside the band is within
    ``margin`` of it horizontally, (3) it belongs to the kept component (largest one not
    touching the grid border, else the largest). ``rooms`` are up to ``n_rooms`` maxima of
    the free-space distance transform at least ``room_separation`` apart (at least two,
    so room-tour plans); ``targets`` are the centroids of free-standing obstacles.
    Raises :class:`MeshSceneError` when no free cell remains.
    """
    from scipy import ndimage

    if resolution <= 0 or margin < 0:
        raise ValueError(f"resolution must be > 0 and margin >= 0, got {resolution}, {margin}")
    fz = floor_height(mesh)
    if fz is None:
        raise MeshSceneError(f"{name}: no floor found (no upward-facing triangles near the bottom of the mesh)")
    top = float(mesh.bounds[1, 2])
    lo, hi = fz + band[0], min(fz + band[1], top - 0.05)
    if hi <= lo:
        raise MeshSceneError(f"{name}: the space between floor (z={fz:.2f}) and top (z={top:.2f}) is too low "
                             f"for a handheld camera")
    cam_z = min(fz + camera_height, 0.5 * (lo + hi) if top - fz < camera_height + 0.3 else np.inf)
    (xmin, ymin, _), (xmax, ymax, _) = mesh.bounds
    cells = (math.ceil((xmax - xmin) / resolution) + 4) * (math.ceil((ymax - ymin) / resolution) + 4)
    if cells > MAX_NAVMAP_CELLS:
        # A mesh in millimetres reads as kilometres: its grid would take tens of GB and the
        # process would be killed for memory instead of hearing why.
        raise MeshSceneError(f"{name}: the footprint is {xmax - xmin:.4g} x {ymax - ymin:.4g} m, too large for a "
                             f"free-space grid at {resolution} m ({cells:.3g} cells, at most {MAX_NAVMAP_CELLS:.3g}); "
                             f"scene files are read in metres: re-export a file in millimetres or centimetres in "
                             f"metres (trimesh: mesh.apply_scale(0.001)); load_user_scene(path, scale=...) "
                             f"rescales for Python use only")
    grid = _Grid(xmin, ymin, xmax, ymax, resolution, pad=2)
    occ = grid.fill(_band_polygons(mesh, lo, hi))
    occ = ndimage.binary_dilation(occ, structure=np.ones((3, 3), bool))  # cover every touched cell
    support = grid.fill(_floor_triangles(mesh, fz))
    support = ndimage.binary_erosion(support, structure=np.ones((3, 3), bool))  # no free cell on the rim
    blocked = occ | ~support
    dist = ndimage.distance_transform_edt(~blocked) * resolution
    free = dist > margin
    labels, n = ndimage.label(free)
    if n == 0:
        raise MeshSceneError(f"{name}: no free space: nowhere on the floor is {margin} m clear of geometry "
                             f"between z={lo:.2f} and {hi:.2f} m")
    sizes = ndimage.sum(free, labels, index=np.arange(1, n + 1))
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))) - {0}
    inner = [k for k in range(1, n + 1) if k not in border]
    pool = inner if inner else list(range(1, n + 1))
    keep = max(pool, key=lambda k: sizes[k - 1])
    free = labels == keep
    nav = NavMap(free=free, origin=(grid.x0, grid.y0), resolution=float(resolution), margin=float(margin),
                 camera_height=float(cam_z))
    rooms = _rooms_from_distance(nav, n_rooms, room_separation)
    targets = _obstacle_targets(nav, occ, free, cam_z)
    return NavMap(free=free, origin=nav.origin, resolution=nav.resolution, margin=nav.margin,
                  camera_height=nav.camera_height, rooms=rooms, targets=targets, doorways=[])


def _rooms_from_distance(nav: NavMap, n_rooms: int, sep: float) -> dict[str, tuple[float, float]]:
    """Well-separated maxima of the clearance inside the free space; at least two."""
    from scipy import ndimage

    d = ndimage.distance_transform_edt(np.pad(nav.free, 1))[1:-1, 1:-1] * nav.resolution
    size = max(3, int(round(1.0 / nav.resolution)) | 1)
    peaks = (d == ndimage.maximum_filter(d, size=size)) & nav.free
    jj, ii = np.nonzero(peaks)
    order = np.argsort(-d[jj, ii], kind="stable")
    pts = nav.to_world(jj[order], ii[order])
    chosen: list[np.ndarray] = []
    for p in pts:
        if all(np.linalg.norm(p - q) >= sep for q in chosen):
            chosen.append(p)
        if len(chosen) >= n_rooms:
            break
    if len(chosen) < 2:  # one open space: add the farthest well-clear free cell
        jj, ii = np.nonzero(nav.free & (d >= min(0.3, 0.5 * d.max())))
        cand = nav.to_world(jj, ii)
        far = cand[int(np.argmax(np.linalg.norm(cand - chosen[0], axis=1)))]
        if np.linalg.norm(far - chosen[0]) > 2 * nav.resolution:
            chosen.append(far)
    return {f"room{k}": (float(p[0]), float(p[1])) for k, p in enumerate(chosen)}


def _obstacle_targets(nav: NavMap, occ: np.ndarray, free: np.ndarray, z: float) -> dict:
    """Centroids of obstacle blobs much smaller than the free space (furniture, not walls:
    a wall ring's bounding box spans the whole room)."""
    from scipy import ndimage

    fj, fi = np.nonzero(free)
    span_j, span_i = fj.max() - fj.min() + 1, fi.max() - fi.min() + 1
    labels, n = ndimage.label(occ)
    out = {}
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        h, w = sl[0].stop - sl[0].start, sl[1].stop - sl[1].start
        if h >= 0.6 * span_j or w >= 0.6 * span_i or (labels[sl] == k).sum() < 4:
            continue
        jj, ii = np.nonzero(labels == k)
        c = nav.to_world(jj.mean(), ii.mean())
        out[f"object{len(out)}"] = (float(c[0]), float(c[1]), float(z - 0.5))
    return out
