"""User-supplied worlds: an MJCF file or a mesh (OBJ, GLB/glTF, PLY) used as a cgsim scene.

``load_user_scene(path) -> UserScene`` has the interface of :class:`cgsim.sim.scenes.Scene`
(``name``, ``description``, ``xml``, ``assets``, ``build_model(n_agents, intrinsics)``,
``navmap()``, ``mesh()``, ``agent_starts(n, rng)``, ``bounds``, ``size``), so the World,
the profiles and the evaluation work on it unchanged. See docs/realism.md
("Bring your own world").

* Mesh files become MuJoCo mesh geoms (in-memory OBJ + PNG assets, vertex colours baked
  into a texture atlas: :mod:`cgsim.sim.mesh_scene`). A textured floor is added when the
  mesh has none (less than half of its footprint covered by upward-facing triangles near
  its bottom), and ceiling lights are always added (mesh formats carry no usable lights).
* MJCF files are compiled with ``mujoco.MjSpec`` (relative asset paths resolve against the
  file's folder); lights and a floor are added the same way when missing; agent mocap
  cameras are added to the spec, so the user's file is never edited.

Ground truth comes from the geometry: ``mesh()`` is the trimesh of what is rendered
(plus the added floor), ``navmap()`` is :func:`cgsim.sim.mesh_scene.navmap_from_mesh`
of it, start poses are :func:`cgsim.sim.scenes.sample_starts` on that navmap.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..types import CameraIntrinsics
from .mesh_scene import (MESH_SUFFIXES, MeshSceneError, floor_coverage, floor_height, load_mesh_file,
                         mesh_from_mjmodel, navmap_from_mesh, parts_to_mjcf, parts_to_trimesh)
from .navmap import NavMap
from .scenes import _intrinsics_list  # one check of the camera list for every scene kind

USER_SCENE_SUFFIXES = (".xml",) + MESH_SUFFIXES


def is_user_scene(name: str) -> bool:
    """True when ``--scene`` names a file rather than a built-in scene: an existing path
    or a name ending in .xml/.obj/.glb/.gltf/.ply/.stl/.off. A built-in name (``office``,
    ``apartment-3``) is never a path, even when the working directory holds a folder of
    that name (``cgsim dataset --scene office --out office`` makes one)."""
    from .scenes import _BUILTIN, _PROCEDURAL

    if name in _BUILTIN or _PROCEDURAL.match(name):
        return False
    return os.path.exists(name) or name.lower().endswith(USER_SCENE_SUFFIXES)


def _agent_camera_kwargs(K: CameraIntrinsics) -> dict:
    # MuJoCo's principal offset is measured the other way round from OpenCV's cx, cy
    # (pinned by tests/sim/test_renderer.py for the built-in scenes).
    return dict(sensor_size=[K.width, K.height], resolution=[K.width, K.height],
                focal_pixel=[K.fx, K.fy], principal_pixel=[(K.width - 1) / 2.0 - K.cx, (K.height - 1) / 2.0 - K.cy])


def _agent_camera_xml(i: int, K: CameraIntrinsics) -> str:
    a = _agent_camera_kwargs(K)
    f = lambda v: " ".join(f"{x:.9g}" for x in v)  # noqa: E731
    return (f'<body name="agent_{i}" mocap="true" pos="0 0 1"><camera name="agent_{i}" pos="0 0 0" '
            f'sensorsize="{f(a["sensor_size"])}" resolution="{f(a["resolution"])}" '
            f'focalpixel="{f(a["focal_pixel"])}" principalpixel="{f(a["principal_pixel"])}"/></body>')


def _light_positions(bounds, floor_z: float) -> list[tuple[float, float, float]]:
    """Ceiling lights on a ~4 m grid (at most 8: MuJoCo's OpenGL light limit)."""
    xmin, ymin, _, xmax, ymax, zmax = bounds
    z = min(zmax - 0.3, floor_z + 2.5) if zmax - floor_z > 1.0 else floor_z + 2.5
    nx = max(1, min(4, int(round((xmax - xmin) / 4.0))))
    ny = max(1, min(8 // nx, int(round((ymax - ymin) / 4.0))))
    xs = xmin + (np.arange(nx) + 0.5) * (xmax - xmin) / nx
    ys = ymin + (np.arange(ny) + 0.5) * (ymax - ymin) / ny
    return [(float(x), float(y), float(z)) for x in xs for y in ys]


def _floor_tiles(bounds, top_z: float, pad: float = 0.5, tile: float = 2.5):
    """Tiles (centre, half) of a 5 cm floor slab covering the footprint + pad."""
    xmin, ymin, _, xmax, ymax, _ = bounds
    x0, y0, x1, y1 = xmin - pad, ymin - pad, xmax + pad, ymax + pad
    nx = max(1, min(8, math.ceil((x1 - x0) / tile)))
    ny = max(1, min(8, math.ceil((y1 - y0) / tile)))
    xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
    return [(((xs[i] + xs[i + 1]) / 2, (ys[j] + ys[j + 1]) / 2, top_z - 0.025),
             ((xs[i + 1] - xs[i]) / 2, (ys[j + 1] - ys[j]) / 2, 0.025)) for i in range(nx) for j in range(ny)]


class UserScene:
    """A scene loaded from a user file; the interface of :class:`cgsim.sim.scenes.Scene`.

    Attributes: ``name`` (file stem), ``description``, ``path``, ``kind`` ("mjcf" or
    "mesh"), ``bounds`` (xmin, ymin, zmin, xmax, ymax, zmax) m, ``size``, ``added``
    (what was added: "floor", "lights").
    """

    def __init__(self, path: str | Path, up: str | None = None, scale: float = 1.0, seed: int = 0):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such scene file")
        self.name = self.path.stem
        self.kind = "mjcf" if self.path.suffix.lower() == ".xml" else "mesh"
        self.seed = int(seed)
        self.added: list[str] = []
        self._navmaps: dict = {}
        if self.kind == "mesh":
            self._init_mesh(up, scale)
        else:
            self._init_mjcf()
        m = self._gt_mesh
        self.bounds = tuple(float(v) for v in np.concatenate([m.bounds[0], m.bounds[1]]))
        b = np.asarray(self.bounds)
        self.size = tuple(float(v) for v in b[3:] - b[:3])
        self.description = (f"user {self.kind} scene from {self.path}"
                            + (f" (added: {', '.join(self.added)})" if self.added else ""))
        self.navmap()  # fail at load time, naming the file, when there is no free space

    # ------------------------------------------------------------------ mesh files
    def _init_mesh(self, up, scale):
        import trimesh

        from .scene_builder import SceneSpec
        from .textures import encode_png, make_texture

        parts = load_mesh_file(self.path, up=up, scale=scale)
        asset_xml, body_xml, assets = parts_to_mjcf(parts)
        gt = parts_to_trimesh(parts)
        fz = floor_height(gt)
        bounds = tuple(np.concatenate(gt.bounds))
        extra_assets, extra_body, extra_mesh = [], [], []
        if floor_coverage(gt, fz) < 0.5:
            top = float(gt.bounds[0, 2]) if fz is None else fz
            for k, (c, h) in enumerate(_floor_tiles(bounds, top)):
                name = f"floor_tex{k:02d}"
                img = make_texture("planks", int(np.random.SeedSequence([self.seed, k]).generate_state(1)[0]), (256, 256))
                assets[f"{name}.png"] = encode_png(img)
                extra_assets.append(f'    <texture name="{name}" type="2d" file="{name}.png"/>')
                extra_assets.append(f'    <material name="floor_mat{k:02d}" texture="{name}" texuniform="false" '
                                    f'texrepeat="1 1" specular="0.05" shininess="0.1" reflectance="0"/>')
                extra_body.append(f'    <geom name="floor{k:02d}" type="box" pos="{c[0]:.6g} {c[1]:.6g} {c[2]:.6g}" '
                                  f'size="{h[0]:.6g} {h[1]:.6g} {h[2]:.6g}" material="floor_mat{k:02d}" '
                                  f'contype="0" conaffinity="0"/>')
                box = trimesh.creation.box(extents=2 * np.asarray(h))
                box.apply_translation(c)
                extra_mesh.append(box)
            self.added.append("floor")
            gt = trimesh.util.concatenate([gt] + extra_mesh)
            fz = floor_height(gt)
            bounds = tuple(np.concatenate(gt.bounds))
        lights = "\n".join(f'    <light pos="{x:.6g} {y:.6g} {z:.6g}" dir="0 0 -1" directional="false" '
                           f'diffuse="0.3 0.3 0.3" specular="0 0 0" castshadow="false" attenuation="1 0 0"/>'
                           for (x, y, z) in _light_positions(bounds, fz if fz is not None else bounds[2]))
        self.added.append("lights")
        self._spec = SceneSpec(name=self.name, body_xml="\n".join([body_xml] + extra_body),
                               asset_xml_materials="\n".join([asset_xml] + extra_assets), textures=[],
                               lights_xml=lights, bounds=bounds, rooms={}, doorways=[], targets={},
                               camera_height=1.4, headlight=0.4)
        self._assets = assets
        self._gt_mesh = gt
        try:
            self.build_model(0)
        except Exception as e:
            raise MeshSceneError(f"{self.path}: MuJoCo could not compile the converted mesh ({e})") from e

    # ------------------------------------------------------------------ MJCF files
    def _mjcf_spec(self):
        import mujoco

        try:
            spec = mujoco.MjSpec.from_file(str(self.path))
        except Exception as e:
            raise MeshSceneError(f"{self.path}: not a loadable MJCF file ({e})") from e
        for attr in ("meshdir", "texturedir"):
            d = getattr(spec, attr) or ""
            if not os.path.isabs(d):
                setattr(spec, attr, str((self.path.parent / d).resolve()) + os.sep)
        return spec

    def _init_mjcf(self):
        import mujoco

        spec = self._mjcf_spec()
        try:
            model = spec.compile()
        except Exception as e:
            raise MeshSceneError(f"{self.path}: MuJoCo could not compile it ({e})") from e
        gt = mesh_from_mjmodel(model)
        fz = floor_height(gt)
        self._add_floor = None
        if floor_coverage(gt, fz) < 0.5:
            import trimesh

            top = float(gt.bounds[0, 2]) if fz is None else fz
            b = tuple(np.concatenate(gt.bounds))
            self._add_floor = _floor_tiles(b, top)
            boxes = []
            for c, h in self._add_floor:
                box = trimesh.creation.box(extents=2 * np.asarray(h))
                box.apply_translation(c)
                boxes.append(box)
            gt = trimesh.util.concatenate([gt] + boxes)
            fz = floor_height(gt)
            self.added.append("floor")
        self._add_lights = None
        if model.nlight == 0:
            b = tuple(np.concatenate(gt.bounds))
            self._add_lights = _light_positions(b, fz if fz is not None else b[2])
            self.added.append("lights")
        self._gt_mesh = gt
        self._assets = {}

    def _decorated_spec(self):
        spec = self._mjcf_spec()
        for k, (c, h) in enumerate(self._add_floor or []):
            spec.worldbody.add_geom(name=f"cgsim_floor{k:02d}", type=__import__("mujoco").mjtGeom.mjGEOM_BOX,
                                    pos=list(c), size=list(h), rgba=[0.55, 0.5, 0.45, 1], contype=0, conaffinity=0)
        for (x, y, z) in self._add_lights or []:
            spec.worldbody.add_light(pos=[x, y, z], dir=[0, 0, -1], diffuse=[0.3, 0.3, 0.3], specular=[0, 0, 0])
        return spec

    # ------------------------------------------------------------------ Scene interface
    @property
    def xml(self) -> str:
        """MJCF text (no agents); textures/meshes are files in :attr:`assets` (mesh scenes)
        or absolute paths (MJCF scenes)."""
        if self.kind == "mesh":
            return self._spec.to_xml(png_textures=True, agents_xml="")
        spec = self._decorated_spec()
        spec.compile()
        return spec.to_xml()

    @property
    def assets(self) -> dict[str, bytes]:
        """``{"file name": bytes}`` for ``MjModel.from_xml_string(scene.xml, assets)``."""
        return dict(self._assets)

    def build_model(self, n_agents: int = 0,
                    intrinsics: CameraIntrinsics | Sequence[CameraIntrinsics] | None = None,
                    shadows: bool = False, shadowsize: int = 512, textures: bool = True):
        """Compile a ``mujoco.MjModel`` with ``n_agents`` mocap bodies/cameras ``agent_<i>``
        (same contract as :meth:`cgsim.sim.scenes.Scene.build_model`; ``textures`` is
        accepted for interface compatibility, user textures are always loaded)."""
        import mujoco

        Ks = _intrinsics_list(n_agents, intrinsics)
        ow = max([640] + [k.width for k in Ks])
        oh = max([480] + [k.height for k in Ks])
        if self.kind == "mesh":
            agents = "\n    ".join(_agent_camera_xml(i, k) for i, k in enumerate(Ks))
            xml = self._spec.to_xml(png_textures=True, agents_xml=agents, offscreen=(ow, oh),
                                    shadows=shadows, shadowsize=shadowsize)
            model = mujoco.MjModel.from_xml_string(xml, assets=self._assets)
        else:
            spec = self._decorated_spec()
            for i, K in enumerate(Ks):
                body = spec.worldbody.add_body(name=f"agent_{i}", mocap=True, pos=[0, 0, 1])
                body.add_camera(name=f"agent_{i}", **_agent_camera_kwargs(K))
            spec.visual.global_.offwidth = max(ow, spec.visual.global_.offwidth)
            spec.visual.global_.offheight = max(oh, spec.visual.global_.offheight)
            model = spec.compile()
            # near plane 2 cm absolute, as in the built-in scenes (MuJoCo's is relative to extent)
            model.vis.map.znear = 0.02 / max(model.stat.extent, 1e-6)
        for i, k in enumerate(Ks):
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"agent_{i}")
            model.cam_fovy[cid] = math.degrees(2 * math.atan(k.height / (2 * k.fy)))
        return model

    def navmap(self, resolution: float = 0.05, margin: float = 0.35,
               band: tuple[float, float] = (0.3, 2.0)) -> NavMap:
        """Free floor space derived from the geometry (:func:`navmap_from_mesh`); cached."""
        key = (float(resolution), float(margin), tuple(band))
        if key not in self._navmaps:
            self._navmaps[key] = navmap_from_mesh(self._gt_mesh, resolution, margin, band, name=str(self.path))
        return self._navmaps[key]

    def mesh(self):
        """``trimesh.Trimesh`` of the rendered geometry (plus an added floor), world frame, m."""
        return self._gt_mesh.copy()

    def agent_starts(self, n: int, rng: np.random.Generator, min_separation: float = 1.0) -> np.ndarray:
        """``n`` level start poses T_world_cam [n, 4, 4] on free cells, spread apart."""
        from .scenes import sample_starts

        return sample_starts(self.navmap(), n, rng, min_separation)


@functools.lru_cache(maxsize=8)
def _cached(path: str, mtime: float, up: str | None, scale: float) -> UserScene:
    return UserScene(path, up=up, scale=scale)


def load_user_scene(path: str | Path, up: str | None = None, scale: float = 1.0) -> UserScene:
    """Load an MJCF (.xml) or mesh (.obj/.glb/.gltf/.ply/.stl/.off) file as a scene.

    up / scale apply to meshes (see :func:`cgsim.sim.mesh_scene.load_mesh_file`). Cached
    per (path, modification time, up, scale). Raises FileNotFoundError for a missing
    file and :class:`MeshSceneError` (a ValueError) for unreadable files, missing
    textures and scenes without free space (the latter when the navmap is first built).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such scene file")
    if p.suffix.lower() not in USER_SCENE_SUFFIXES:
        raise MeshSceneError(f"{p}: unsupported scene file type {p.suffix!r}; expected one of {USER_SCENE_SUFFIXES}")
    rp = str(p.resolve())
    return _cached(rp, os.path.getmtime(rp), up, float(scale))
