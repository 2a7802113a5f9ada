"""Bring-your-own worlds: a mesh (OBJ with texture, PLY with vertex colours) or an MJCF
file becomes a scene that renders, plans and has ground truth; bad input is a clear error."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import trimesh

from cgsim.sim.mesh_scene import MeshSceneError
from cgsim.sim.renderer import SceneRenderer
from cgsim.sim.user_scene import is_user_scene, load_user_scene
from cgsim.types import CameraIntrinsics

K = CameraIntrinsics.from_fov(64, 48, 60.0)
INNER = (0.7, 0.9, 1.3, 1.5)  # inner box footprint (xmin, ymin, xmax, ymax), 0.8 m high


def room_mesh(inner=True, fill=False):
    """A closed 4 x 5 x 2.5 m room (10 cm walls, floor, ceiling) with an inner box."""
    parts = []

    def box(c, e):
        b = trimesh.creation.box(extents=e)
        b.apply_translation(c)
        parts.append(b)

    box((2, 2.5, -0.025), (4.2, 5.2, 0.05))
    box((2, -0.05, 1.25), (4.2, 0.1, 2.5))
    box((2, 5.05, 1.25), (4.2, 0.1, 2.5))
    box((-0.05, 2.5, 1.25), (0.1, 5.2, 2.5))
    box((4.05, 2.5, 1.25), (0.1, 5.2, 2.5))
    box((2, 2.5, 2.525), (4.2, 5.2, 0.05))
    if inner:
        box(((INNER[0] + INNER[2]) / 2, (INNER[1] + INNER[3]) / 2, 0.4), (0.6, 0.6, 0.8))
    if fill:
        box((2, 2.5, 1.0), (3.9, 4.9, 1.6))
    return trimesh.util.concatenate(parts)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    import PIL.Image

    d = tmp_path_factory.mktemp("user_scenes")
    m = room_mesh()
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (128, 128, 3)).astype(np.uint8)
    v = m.vertices
    uv = np.stack([(v[:, 0] + v[:, 2]) / 5.0, (v[:, 1] + 0.5 * v[:, 2]) / 6.0], 1)
    tm = trimesh.Trimesh(v, m.faces, visual=trimesh.visual.TextureVisuals(uv=uv, image=PIL.Image.fromarray(img)),
                         process=False)
    (d / "obj").mkdir()
    tm.export(d / "obj" / "room.obj")
    c = trimesh.Trimesh(v, m.faces, process=False)
    c.visual.vertex_colors = rng.integers(0, 255, (len(v), 4)).astype(np.uint8)
    c.export(d / "room.ply")
    (d / "nofloor").mkdir()
    walls = room_mesh()
    walls.update_faces(walls.triangles_center[:, 2] > 0.01)  # strip the floor slab's top and sides
    walls.remove_unreferenced_vertices()
    walls.export(d / "nofloor" / "walls.ply")
    room_mesh(fill=True).export(d / "full.ply")
    (d / "garbage.obj").write_text("this is not an obj file\n")
    (d / "mjcf").mkdir()
    (d / "mjcf" / "room.xml").write_text("""<mujoco model="r">
  <asset><texture name="g" type="2d" builtin="checker" rgb1=".8 .8 .8" rgb2=".2 .3 .4" width="64" height="64"/>
  <material name="g" texture="g" texrepeat="8 8"/></asset>
  <worldbody>
    <geom type="plane" size="3 3 0.1" pos="2 2.5 0" material="g"/>
    <geom type="box" size="2.1 0.05 1.25" pos="2 -0.05 1.25" rgba=".7 .4 .3 1"/>
    <geom type="box" size="2.1 0.05 1.25" pos="2 5.05 1.25" rgba=".3 .7 .4 1"/>
    <geom type="box" size="0.05 2.6 1.25" pos="-0.05 2.5 1.25" rgba=".4 .3 .7 1"/>
    <geom type="box" size="0.05 2.6 1.25" pos="4.05 2.5 1.25" rgba=".7 .7 .3 1"/>
    <geom type="box" size="0.3 0.3 0.4" pos="1.0 1.2 0.4" rgba=".9 .1 .1 1"/>
  </worldbody>
</mujoco>""")
    return d


def check_navmap(scene, margin=0.35):
    nav = scene.navmap()
    jj, ii = np.nonzero(nav.free)
    xy = nav.to_world(jj, ii)
    tol = nav.resolution  # cells are rasterised conservatively
    assert np.all((xy[:, 0] > margin - tol) & (xy[:, 0] < 4 - margin + tol))
    assert np.all((xy[:, 1] > margin - tol) & (xy[:, 1] < 5 - margin + tol))
    x0, y0, x1, y1 = INNER
    dx = np.maximum.reduce([x0 - xy[:, 0], np.zeros(len(xy)), xy[:, 0] - x1])
    dy = np.maximum.reduce([y0 - xy[:, 1], np.zeros(len(xy)), xy[:, 1] - y1])
    assert np.hypot(dx, dy).min() > margin - tol, "free cells next to the inner box"
    area = nav.free.sum() * nav.resolution ** 2
    expected = (4 - 2 * margin) * (5 - 2 * margin) - (0.6 + 2 * margin) ** 2
    assert 0.85 * expected < area < 1.05 * expected
    assert len(nav.rooms) >= 2 and nav.camera_height == pytest.approx(1.4, abs=0.05)
    return nav


def render_ok(scene, textured=True, closed=True):
    model = scene.build_model(2, K)
    starts = scene.agent_starts(2, np.random.default_rng(0))
    nav = scene.navmap()
    assert nav.is_free(starts[:, :2, 3]).all()
    with SceneRenderer(model, K) as r:
        for i, T in enumerate(starts):
            rgb, depth = r.render(i, T)
            hit = depth > 0
            assert (hit.all() if closed else hit.mean() > 0.5) and depth.max() < 7.0  # closed: every ray hits
            assert np.all(depth[hit] > 0.1)
            if textured:
                assert rgb.astype(float).std() > 10
    return model


@pytest.mark.parametrize("name", ["obj/room.obj", "room.ply"])
def test_mesh_scene_loads_renders_and_plans(files, name):
    from cgsim.sim.profiles import make_trajectory

    scene = load_user_scene(files / name)
    assert scene.kind == "mesh" and "lights" in scene.added and "floor" not in scene.added
    assert np.allclose(scene.bounds, (-0.1, -0.1, -0.05, 4.1, 5.1, 2.55), atol=1e-5)
    assert np.allclose(scene.mesh().bounds, np.reshape(scene.bounds, (2, 3)), atol=1e-9)
    render_ok(scene)
    nav = check_navmap(scene)
    traj = make_trajectory("room-tour", nav, 8.0, np.random.default_rng(1))
    assert nav.is_free(traj.position(np.linspace(traj.t_start, traj.t_end, 200))[:, :2]).all()
    assert scene is load_user_scene(files / name)  # cached
    assert scene.assets and "<mesh" in scene.xml


def test_textured_obj_keeps_its_texture(files):
    """The OBJ texture reaches MuJoCo: the mesh geom's material has a texture."""
    model = load_user_scene(files / "obj" / "room.obj").build_model(0)
    mat = model.geom_matid[0]
    assert mat >= 0 and model.mat_texid[mat].max() >= 0


def test_missing_floor_is_added(files):
    scene = load_user_scene(files / "nofloor" / "walls.ply")
    assert "floor" in scene.added
    render_ok(scene, textured=False)
    check_navmap(scene)


def test_mjcf_scene(files):
    scene = load_user_scene(files / "mjcf" / "room.xml")
    assert scene.kind == "mjcf" and scene.added == ["lights"]
    model = render_ok(scene, closed=False)  # no ceiling: the sky reads depth 0
    assert model.nlight >= 1
    check_navmap(scene)
    import mujoco

    mujoco.MjModel.from_xml_string(scene.xml, scene.assets)  # the xml property is self-contained


def test_world_runs_on_a_user_scene(files, monkeypatch):
    import cgsim.sim.scenes as scenes
    from cgsim.sim.world import World, WorldConfig

    real = scenes.load_scene
    monkeypatch.setattr(scenes, "load_scene",
                        lambda name: load_user_scene(name) if is_user_scene(name) else real(name))
    cfg = WorldConfig.simple(str(files / "room.ply"), n_agents=2, profile="room-tour", duration_s=1.0,
                             width=32, height=24, fps=5.0)
    with World(cfg) as w:
        f, g = w.frame(1, 3)
        assert f.rgb.shape == (24, 32, 3) and np.all(g.depth > 0)


def test_errors_name_the_problem(files, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_user_scene(tmp_path / "nope.obj")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(MeshSceneError, match="unsupported scene file type"):
        load_user_scene(tmp_path / "x.txt")
    with pytest.raises(MeshSceneError, match="garbage.obj"):
        load_user_scene(files / "garbage.obj")
    with pytest.raises(MeshSceneError, match="no free space"):
        load_user_scene(files / "full.ply")
    # a textured OBJ whose image went missing
    import shutil

    d = tmp_path / "broken"
    shutil.copytree(files / "obj", d)
    for png in d.glob("*.png"):
        png.unlink()
    with pytest.raises(MeshSceneError, match="missing texture"):
        load_user_scene(d / "room.obj")
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody><geom type='box'/></worldbody>")
    with pytest.raises(MeshSceneError, match="bad.xml"):
        load_user_scene(tmp_path / "bad.xml")
    assert is_user_scene("foo/bar.glb") and not is_user_scene("apartment")


def test_glb_is_read_y_up(files):
    """glTF is y-up by spec: a room stored y-up comes back z-up with the same bounds."""
    m = room_mesh()
    m.visual.face_colors = np.tile([180, 150, 120, 255], (len(m.faces), 1)).astype(np.uint8)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # z-up world -> y-up file
    m.apply_transform(T)
    m.export(files / "room.glb")
    scene = load_user_scene(files / "room.glb")
    assert np.allclose(scene.bounds, (-0.1, -0.1, -0.05, 4.1, 5.1, 2.55), atol=1e-5)
    check_navmap(scene)


def test_more_bad_meshes_are_clear_errors(tmp_path):
    (tmp_path / "cut.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(MeshSceneError, match=r"cut.ply: could not read the mesh"):
        load_user_scene(tmp_path / "cut.ply")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshSceneError, match=r"points.obj: the file holds no triangles"):
        load_user_scene(tmp_path / "points.obj")
    (tmp_path / "nomtl.obj").write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n")
    with pytest.raises(MeshSceneError, match=r"missing texture/material file\(s\): .*gone.mtl"):
        load_user_scene(tmp_path / "nomtl.obj")


def test_a_mission_names_a_user_scene_file(files, tmp_path):
    """A mission's ``scene`` may be a mesh/MJCF path, relative to the mission file."""
    import shutil

    from cgsim.mission import load_mission
    from cgsim.mission.spec import MissionError

    shutil.copy(files / "room.ply", tmp_path / "room.ply")
    text = "name: mine\nscene: {scene}\nduration_s: 1.0\nagents:\n  - {{name: agent_0, profile: room-tour}}\n"
    (tmp_path / "m.yaml").write_text(text.format(scene="room.ply"))
    spec = load_mission(str(tmp_path / "m.yaml"))
    assert spec.scene == str(tmp_path / "room.ply")
    (tmp_path / "bad.yaml").write_text(text.format(scene="gone.obj"))
    with pytest.raises(MissionError, match="gone.obj"):
        load_mission(str(tmp_path / "bad.yaml"))


def test_builtin_scene_names_win_over_same_named_folders(tmp_path, monkeypatch):
    """`cgsim dataset --scene office --out office` leaves a folder named office; the next
    --scene office used to be read as that (unsupported, suffix-less) file."""
    (tmp_path / "office").mkdir()
    (tmp_path / "apartment-3").mkdir()
    monkeypatch.chdir(tmp_path)
    assert not is_user_scene("office") and not is_user_scene("apartment-3")
    assert is_user_scene(str(tmp_path / "office"))  # an explicit path stays a path
    from cgsim.sim.scenes import load_scene

    assert load_scene("office").name == "office"


def test_a_mesh_in_millimetres_is_a_clear_error_not_an_out_of_memory_kill(tmp_path):
    """A 4 x 5 m room written in millimetres reads as 4 x 5 km: the 5 cm free-space grid
    (8e9 cells) took tens of GB before the size check."""
    m = room_mesh(inner=False)
    m.apply_scale(1000.0)
    m.export(tmp_path / "room_mm.ply")
    with pytest.raises(MeshSceneError, match=r"room_mm.ply: the footprint is 4201 x 5201 m.*read in metres"):
        load_user_scene(tmp_path / "room_mm.ply")
    scene = load_user_scene(tmp_path / "room_mm.ply", scale=0.001)
    assert np.allclose(scene.size, (4.2, 5.2, 2.6), atol=1e-6)
