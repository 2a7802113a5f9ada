"""The fast exposure path of camera realism: the depth warp against known answers and against
exact renders, adaptive time sampling, the sensor-noise statistics, knob presets by name, and
the realism parameters in the calibration file the dataset export writes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import fields, replace

import numpy as np
import pytest

from cgsim.sim.camera_effects import (CameraPipeline, adaptive_count, add_sensor_noise, exposure_count,
                                      exposure_weights, pixel_rays, warp_maps)
from cgsim.sim.realism import (CAMERA_KNOBS, IMU_KNOBS, PRESETS, CameraEffects, MotionBlur, RealismRuntime,
                               RollingShutter, get_preset, knob_preset_names, list_presets)
from cgsim.types import CameraIntrinsics

K = CameraIntrinsics.from_fov(64, 48, 60.0)


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    return T


def test_warp_maps_identity_rotation_and_translation():
    rays = pixel_rays(K)
    depth = np.full((48, 64), 2.0)
    mx, my = warp_maps(rays, depth, K, np.eye(4))
    v, u = np.mgrid[0:48, 0:64]
    assert np.allclose(mx, u, atol=1e-4) and np.allclose(my, v, atol=1e-4)
    # new camera yawed by +a about y (x towards z): the centre pixel sees the reference ray at
    # angle a, i.e. reference column cx + fx tan(a); depth does not matter for a rotation
    a = 0.02
    for d in (0.5, 2.0, 0.0):  # 0: no hit (background)
        mx, my = warp_maps(rays, np.full((48, 64), d), K, _rot_y(a))
        assert mx[24, 32] == pytest.approx(32 + K.fx * np.tan(a), abs=1e-3)
    # translation by b along x: a point at depth d shifts by fx b / d (parallax)
    T = np.eye(4)
    T[0, 3] = 0.01
    for d in (0.5, 2.0):
        mx, _ = warp_maps(rays, np.full((48, 64), d), K, T)
        assert np.allclose(mx - u, K.fx * 0.01 / d, atol=1e-4)


def test_exposure_counts_and_weights():
    assert exposure_count(0.015, 0.0, 16) == 16
    assert exposure_count(0.0, 0.025, 1, 9) == 9
    assert exposure_count(0.04, 0.033, 32) == 32  # capped
    taus, w = exposure_weights(48, 0.015, 0.025, 1)
    assert np.array_equal(taus, [0.0]) and np.all(w == 1)
    taus, w = exposure_weights(48, 0.015, 0.025, 7)
    assert np.allclose(w.sum(1), 1) and abs(float(((w[23] + w[24]) / 2) @ taus)) < 1e-3
    # adaptive: a still camera needs one sample; otherwise at least 2 and <= max_step apart
    assert adaptive_count(0.0, 0.5, 16, rolling=False) == 1
    assert adaptive_count(0.2, 0.5, 16, rolling=False) == 2
    assert adaptive_count(3.0, 0.5, 16, rolling=False) == 6
    assert adaptive_count(3.0, 0.5, 16, rolling=True) == 7
    assert adaptive_count(100.0, 0.5, 16, rolling=False) == 16
    assert adaptive_count(3.0, 0.0, 16, rolling=False) == 16  # max_step 0: always the cap
    assert adaptive_count(float("inf"), 0.5, 16, rolling=False) == 16


def test_knob_validation_names_the_field():
    with pytest.raises(ValueError, match="MotionBlur.method"):
        MotionBlur(method="fast")
    with pytest.raises(ValueError, match="RollingShutter.max_step_px"):
        RollingShutter(max_step_px=-1)


class _Strip:
    """A source whose image slides at ``speed`` px/s: motion_px and warps are exact."""

    def __init__(self, speed):
        self.speed = speed
        self.asked = []

    def motion_px(self, t, lo, hi):
        return abs(self.speed) * (hi - lo)

    def linear_images(self, t, taus, lin0):
        self.asked.append(len(taus))
        return [np.roll(lin0, int(round(self.speed * tau)), axis=1) for tau in taus]


def test_pipeline_samples_adaptively_and_a_still_camera_is_unblurred():
    rng = np.random.default_rng(0)
    img = rng.integers(30, 220, (48, 64, 3)).astype(np.uint8)
    fx = CameraEffects(motion_blur=MotionBlur(exposure_s=0.02, samples=16, max_step_px=0.5))
    still = _Strip(0.0)
    out, info = CameraPipeline(fx, K, 10.0, 0, 0).capture(0, 0.0, img, lambda t: img, still)
    assert info["samples"] == 1 and np.array_equal(out, img)
    slow, fast = _Strip(100.0), _Strip(1000.0)  # 2 px and 20 px over 20 ms
    out_s, info_s = CameraPipeline(fx, K, 10.0, 0, 0).capture(0, 0.0, img, lambda t: img, slow)
    out_f, info_f = CameraPipeline(fx, K, 10.0, 0, 0).capture(0, 0.0, img, lambda t: img, fast)
    assert info_s["samples"] == 4 and info_f["samples"] == 16
    gx = lambda a: np.abs(np.diff(a.astype(float), axis=1)).mean()  # noqa: E731
    assert gx(out_f) < gx(out_s) < gx(img)


@pytest.fixture(scope="module")
def world():
    from cgsim.sim.world import World, WorldConfig

    # 160 x 120, the missions' size: at much lower resolutions the point-sampled renders
    # alias so strongly that two sub-pixel-apart renders differ like a blur would
    cfg = WorldConfig.simple("office", n_agents=1, profile="desk-sweep", duration_s=1.6, width=160, height=120,
                             fps=10.0, seed=2)
    w = World(cfg)
    yield w, cfg
    w.close()


def _images(w, cfg, fx, ks):
    w.realism = RealismRuntime.maybe(cfg.with_(camera_effects=fx), w.intrinsics, 1)
    try:
        return [w.frame(0, k) for k in ks]
    finally:
        w.realism = None


@pytest.mark.parametrize("preset", ["phone", "harsh"])
def test_adaptive_sampling_is_close_to_the_full_count_on_a_world(world, preset):
    """Adaptive renders (the default) stay much closer to the knobs' full sample count than
    the unblurred image is; the warp makes the same number of samples; ground truth is
    identical whichever method."""
    w, cfg = world
    cam = PRESETS[preset].camera
    mb, rs = cam.motion_blur, cam.rolling_shutter
    ks = (6, 12)
    adaptive = _images(w, cfg, CameraEffects(motion_blur=mb, rolling_shutter=rs), ks)
    full = _images(w, cfg, CameraEffects(motion_blur=replace(mb, max_step_px=0.0),
                                         rolling_shutter=replace(rs, max_step_px=0.0)), ks)
    warp = _images(w, cfg, CameraEffects(motion_blur=replace(mb, method="warp"),
                                         rolling_shutter=replace(rs, method="warp")), ks)
    clean = [w.frame(0, k) for k in ks]
    for (fa, ga), (ff, gf), (fw, gw), (fc, gc) in zip(adaptive, full, warp, clean):
        assert 2 <= ga.extra["samples"] < gf.extra["samples"] == exposure_count(
            mb.exposure_s, rs.readout_s, mb.samples, rs.strips)
        assert gw.extra["samples"] == ga.extra["samples"]
        for g in (ga, gf, gw):
            assert np.array_equal(g.T_world_cam, gc.T_world_cam) and np.array_equal(g.depth, gc.depth)
        d_adaptive = np.abs(fa.rgb.astype(float) - ff.rgb).mean()
        d_none = np.abs(fc.rgb.astype(float) - ff.rgb).mean()
        assert d_none > 0.2, "the exposure changed (almost) nothing: motion too slow for this test"
        assert d_adaptive < 0.7 * d_none, (preset, d_adaptive, d_none)
        assert not np.array_equal(fw.rgb, fc.rgb)


@pytest.mark.parametrize("method", ["render", "warp"])
def test_world_realism_is_seeded_and_order_independent(world, method):
    w, cfg = world
    cam = PRESETS["phone"].camera
    fx = replace(cam, motion_blur=replace(cam.motion_blur, method=method),
                 rolling_shutter=replace(cam.rolling_shutter, method=method))
    a = _images(w, cfg, fx, (3, 5))
    b = _images(w, cfg, fx, (5, 3))[::-1]  # other order, fresh runtime
    for (x, _), (y, _) in zip(a, b):
        assert np.array_equal(x.rgb, y.rgb)


@pytest.mark.parametrize("e", [8.0, 1000.0])
def test_sensor_noise_is_poisson_gaussian(e):
    """Mean and variance of the electrons are e and e + read^2 in both regimes (exact Poisson
    below 20 e-, one Gaussian above); the dim regime keeps Poisson's integer counts."""
    fw, read = 2000.0, 0.0 if e < 20 else 3.0
    lin = np.full((200, 200, 3), e / fw, np.float32)
    out = add_sensor_noise(lin, 1.0, fw, read, np.random.default_rng(7)).astype(np.float64) * fw
    assert out.mean() == pytest.approx(e, rel=0.01)
    assert out.var() == pytest.approx(e + read ** 2, rel=0.03)
    if e < 20:
        assert np.allclose(out, np.round(out), atol=1e-2)


def test_knob_presets_by_name():
    names = knob_preset_names()
    assert len(names) == len(CAMERA_KNOBS) + len(IMU_KNOBS) and not set(names) & set(list_presets())
    p = get_preset("camera.rolling_shutter")
    assert p.camera.active == ("rolling_shutter",) and not p.imu
    assert p.camera.rolling_shutter == PRESETS["harsh"].camera.rolling_shutter
    assert get_preset("imu.saturation").imu.active == ("saturation",)
    for bad in ("camera.nope", "imu.", "gpu.jpeg"):
        with pytest.raises(KeyError, match="unknown realism preset"):
            get_preset(bad)
    from cgsim.sim.world import WorldConfig

    WorldConfig(preset="imu.bias_drift")  # valid wherever a preset name is


def test_export_writes_every_realism_parameter_into_calib(tmp_path):
    """Round trip: the calib.yaml of an exported dataset holds every parameter of every
    active IMU (and camera) knob and the per-agent draws, equal to the runtime's."""
    from cgsim.datasets import load_sequence
    from cgsim.sim.export import export_dataset
    from cgsim.sim.world import World, WorldConfig

    cfg = WorldConfig.simple("office", n_agents=2, profile="desk-sweep", duration_s=0.3, width=32, height=24,
                             seed=4, preset="harsh")
    export_dataset(cfg, tmp_path, write_depth=False, progress=False)
    with World(cfg) as w:
        for i in range(2):
            seq = load_sequence(tmp_path / f"agent_{i}")
            got = seq.calib["realism"]
            want = w.realism.calibration(i)["realism"]
            assert got["preset"] == "harsh"
            for knob_name, knob in IMU_KNOBS.items():
                params = got["imu"][knob_name]
                assert set(params) == {f.name for f in fields(knob)}, knob_name
                for f in fields(knob):
                    assert params[f.name] == pytest.approx(getattr(PRESETS["harsh"].imu.__getattribute__(knob_name),
                                                                   f.name)), (knob_name, f.name)
            for knob_name, knob in CAMERA_KNOBS.items():
                assert set(got["camera"][knob_name]) == {f.name for f in fields(knob)}, knob_name
            assert set(got["imu_draws"]) == set(want["imu_draws"])
            for k, v in want["imu_draws"].items():
                np.testing.assert_allclose(got["imu_draws"][k], v, rtol=0, atol=1e-15)
            np.testing.assert_allclose(got["imu_draws"]["M_accel"], w.realism.imu[i].M_accel, atol=1e-15)
        # the two agents draw different sensors
        assert not np.allclose(load_sequence(tmp_path / "agent_0").calib["realism"]["imu_draws"]["M_gyro"],
                               load_sequence(tmp_path / "agent_1").calib["realism"]["imu_draws"]["M_gyro"])


def test_realism_ablation_detail_table(tmp_path):
    """``cgsim ablate --what realism`` adds per-agent ATE / PSNR / frames and the merged
    pairs' alignment error, read back from each run's metrics.json."""
    import json

    from cgsim.mission.ablate import realism_details

    run = tmp_path / "a"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({
        "agents": {"agent_0": {"ate_rmse_m": 0.02, "ate_rmse_sim3_m": 0.01, "sim3_scale": 1.1, "psnr_db": 27.0,
                               "frames": 46, "keyframes": 10},
                   "agent_1": {"ate_rmse_m": 0.04, "ate_rmse_sim3_m": 0.03, "sim3_scale": 0.9, "psnr_db": 25.0,
                               "frames": 50, "keyframes": 12}},
        "pairs": [{"merged": True, "trans_err_m": 0.05, "rot_err_deg": 1.5},
                  {"merged": False, "trans_err_m": float("nan"), "rot_err_deg": float("nan")}]}))
    md = realism_details([{"label": "realism phone", "run_dir": str(run)},
                          {"label": "realism harsh", "run_dir": str(tmp_path / "missing")}])
    lines = md.strip().splitlines()
    assert lines[-2] == "| realism phone | 3.00 | 2.00 | 1.000 | 26.0 | 48 | 11 | 1 | 5.00 | 1.50 |"
    assert lines[-1].startswith("| realism harsh | -")
