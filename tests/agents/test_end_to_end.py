"""A tiny end-to-end run: a dataset written with cgsim.datasets from a synthetic Gaussian scene
(rendered RGB-D along a smooth path, analytic IMU), then run_slam and its outputs."""

import json

import numpy as np
import pytest
import torch

from agents.config import SlamConfig
from agents.runner import run_slam
from cgsim.datasets import DatasetWriter, load_sequence, read_tum_trajectory
from cgsim.eval import imu_scale_check
from cgsim.geometry import se3_from_rt, so3_exp, so3_log
from cgsim.splat.rasterize import render
from cgsim.types import CameraIntrinsics, ImuNoise, ImuSamples

from test_tracker import textured_room  # noqa: E402

G_W = np.array([0.0, 9.81, 0.0])  # the synthetic world is y-down
T_CAM_IMU = se3_from_rt(so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.array([0.01, 0.0, 0.0]))


def cam_pose(t):
    return se3_from_rt(so3_exp(np.array([0.02 * np.sin(1.5 * t), -0.08 * t, 0.01 * t])),
                       np.array([0.12 * t, 0.02 * np.sin(2 * t), 0.05 * t]))


def imu(t0, t1, rate=200.0, h=1e-4):
    ts = np.arange(np.floor(t0 * rate) + 1, np.floor(t1 * rate + 1e-9) + 1) / rate
    acc, gyr = [], []
    for t in ts:
        Tm, T0, Tp = (cam_pose(s) @ T_CAM_IMU for s in (t - h, t, t + h))
        acc.append(T0[:3, :3].T @ ((Tp[:3, 3] - 2 * T0[:3, 3] + Tm[:3, 3]) / h ** 2 - G_W))
        gyr.append(so3_log(Tm[:3, :3].T @ Tp[:3, :3]) / (2 * h))
    return ImuSamples(ts, np.array(acc).reshape(-1, 3), np.array(gyr).reshape(-1, 3))


def write_dataset(root, frames: int):
    g = textured_room()
    intr = CameraIntrinsics.from_fov(64, 48, 60.0)
    with DatasetWriter(root, intr, T_CAM_IMU, ImuNoise.zero(), extra_calib={"fps": 10.0}) as w:
        w.add_imu(imu(-0.5, 0.0))
        for i in range(frames):
            t = 0.1 * i
            if i:
                w.add_imu(imu(t - 0.1, t))
            with torch.no_grad():
                r = render(g, cam_pose(t), intr.K, intr.width, intr.height)
            rgb = (r.color.numpy().clip(0, 1) * 255).round().astype(np.uint8)
            depth = np.where(r.opacity.numpy() > 0.5, r.depth.numpy(), 0).astype(np.float32)
            w.add_frame(t, rgb, depth, cam_pose(t))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    torch.set_flush_denormal(True)
    return write_dataset(tmp_path_factory.mktemp("synthetic") / "agent_0", 8)


def test_run_slam_writes_everything(dataset, tmp_path):
    cfg = SlamConfig().replace(mapping={"iterations_per_keyframe": 8})
    out = tmp_path / "run"
    m = run_slam(dataset, out, cfg, depth_model="simulated", motion_prior="imu", progress=False)
    for name in ("trajectory.txt", "keyframes.txt", "map.ply", "config.yaml", "metrics.json",
                 "trajectory.png", "recording.rrd"):
        assert (out / name).is_file(), name
    t, T = read_tum_trajectory(out / "trajectory.txt")
    np.testing.assert_allclose(t, 0.1 * np.arange(8), atol=1e-6)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-6)
    saved = json.loads((out / "metrics.json").read_text())
    for k in ("ate_rmse_m", "ate_rmse_sim3_m", "psnr_db", "ssim", "frames", "keyframes", "fps", "peak_rss_mib"):
        assert k in saved and np.isfinite(saved[k]), k
    assert saved["frames"] == 8 and saved["keyframes"] >= 2
    assert saved["depth_model"] == "simulated" and saved["depth_model_uses_ground_truth"]
    assert m["ate_rmse_m"] < 0.05  # 8 frames, 10 cm of motion: a loose sanity bound
    assert SlamConfig.from_yaml(out / "config.yaml").mapping.iterations_per_keyframe == 8
    # the IMU's view of the scale, from the written trajectory and the dataset's own IMU
    seq = load_sequence(dataset)
    direct = imu_scale_check(t, T, seq.imu, seq.T_cam_imu).to_dict()
    assert saved["imu_scale"].keys() == direct.keys()
    for k, v in direct.items():  # strict JSON: a NaN field is null in the file
        if isinstance(v, float) and not np.isfinite(v):
            assert saved["imu_scale"][k] is None, k
        else:
            np.testing.assert_allclose(saved["imu_scale"][k], v, rtol=1e-6, atol=1e-9, err_msg=k)
    assert "NaN" not in (out / "metrics.json").read_text()
    assert direct["windows"] == 1 and direct["frames"] == 8  # 0.7 s of frames: one 1 s window
    # the scale-observability bound, recomputed from the dataset's ground truth and IMU noise
    from cgsim.eval import depth_scale_std, imu_scale_crlb
    from cgsim.models.depth import SimulatedDepthParams

    sb = saved["scale_bound"]
    nz = seq.imu_noise
    kw = dict(accel_noise_density=nz.accel_noise_density, gyro_noise_density=nz.gyro_noise_density,
              accel_random_walk=nz.accel_random_walk)
    imu = imu_scale_crlb(seq.timestamps[:8], seq.gt_poses[:8, :3, 3], vision_tilt_sigma_rad=np.radians(0.1), **kw)
    gyro = imu_scale_crlb(seq.timestamps[:8], seq.gt_poses[:8, :3, 3], **kw)
    p = SimulatedDepthParams()
    assert sb["depth_calls"] == saved["depth_calls"] >= 2
    assert sb["depth_std"] == pytest.approx(depth_scale_std(sb["depth_calls"], p.scale_sigma, p.scale_correlation))
    assert sb["imu_along_std"] == pytest.approx(imu.along, rel=1e-9)
    assert sb["imu_along_std_gyro_tilt"] == pytest.approx(gyro.along, rel=1e-9)
    assert sb["imu_along_std"] <= sb["imu_along_std_gyro_tilt"] * (1 + 1e-6)   # vision's rotation only helps
    assert sb["fused_along_std"] <= min(sb["depth_std"], sb["imu_along_std"])
    assert sb["fused_along_std"] <= sb["fused_along_std_gyro_tilt"] * (1 + 1e-6)
    assert sb["sim3_scale_error"] == pytest.approx(abs(np.log(saved["sim3_scale"])), rel=1e-9)
    assert sb["sigmas"] == pytest.approx(sb["sim3_scale_error"] / sb["fused_along_std"], rel=1e-9)


def test_imu_scale_in_metrics_is_none_or_a_reason_when_it_cannot_be_had(dataset):
    from agents.runner import _imu_scale

    seq = load_sequence(dataset)
    t = 0.1 * np.arange(len(seq))
    T = np.asarray(seq.gt_poses)
    assert _imu_scale(seq, t, T)["frames"] == len(seq)
    seq.T_cam_imu_known = False  # a real TUM folder: the camera-IMU transform is a guess
    assert _imu_scale(seq, t, T) is None
    seq = load_sequence(dataset)
    seq.imu = ImuSamples(seq.imu.t, seq.imu.accel, None)  # accelerometer only (TUM RGB-D)
    assert _imu_scale(seq, t, T) is None
    seq = load_sequence(dataset)
    err = _imu_scale(seq, t[:3], T[:3])  # too short for a window: said, not raised
    assert set(err) == {"error"} and "no window" in err["error"]


def test_scale_bound_needs_ground_truth_on_every_frame_and_names_failures(dataset):
    from types import SimpleNamespace

    from agents.runner import _scale_bound

    from agents.config import SlamConfig
    from cgsim.models.depth import OracleDepth, SimulatedDepth

    seq = load_sequence(dataset)
    imu_cfg, cv_cfg = SlamConfig(), SlamConfig().replace(motion_prior={"kind": "constant_velocity"})
    agent = SimpleNamespace(depth_model=None, depth_calls=0, cfg=imu_cfg)   # a model without an error model
    sb = _scale_bound(seq, agent, len(seq), 1.02)
    assert sb["depth_std"] is None and sb["fused_along_std"] == sb["imu_along_std"] > 0
    assert sb["depth_sigmas"] is None and sb["bound"] == sb["imu_along_std"]
    # which bound the sigmas are against: depth + VIO with the IMU, depth alone without it, none
    # with exact depth
    sim = SimpleNamespace(depth_model=SimulatedDepth(), depth_calls=6, cfg=imu_cfg)
    both = _scale_bound(seq, sim, len(seq), 1.02)
    assert both["bound"] == both["fused_along_std"] < both["depth_std"]
    assert both["sigmas"] == pytest.approx(np.log(1.02) / both["fused_along_std"])
    sim.cfg = cv_cfg
    cv = _scale_bound(seq, sim, len(seq), 1.02)
    assert cv["bound"] == cv["depth_std"] and cv["sigmas"] == pytest.approx(np.log(1.02) / cv["depth_std"])
    exact = _scale_bound(seq, SimpleNamespace(depth_model=OracleDepth(), depth_calls=6, cfg=imu_cfg), len(seq), 1.02)
    assert exact["bound"] is None and exact["sigmas"] is None and exact["depth_std"] == 0.0
    assert "oracle" in exact["bound_applies"]
    assert sb["sim3_scale_error"] == pytest.approx(np.log(1.02))
    seq.gt_valid[3] = False                                    # a frame without ground truth
    assert _scale_bound(seq, agent, len(seq), 1.02) is None
    seq.gt_valid[3] = True
    seq.timestamps = seq.timestamps[::-1].copy()               # broken stamps: a reason, not a crash
    assert "error" in _scale_bound(seq, agent, len(seq), 1.02)
    seq = load_sequence(dataset)
    seq.imu = ImuSamples(seq.imu.t, seq.imu.accel, None)       # accelerometer only: no tilt model
    assert _scale_bound(seq, agent, len(seq), 1.02) is None


_RUN_IN_CHILD = """
import hashlib, sys
from agents.config import SlamConfig
from agents.runner import run_slam
run_slam(sys.argv[1], sys.argv[2], SlamConfig(), progress=False, record=False)
import cgsim.splat.raster_numba as rn
hits = sum(sum(d.stats.cache_hits.values()) for d in rn._SER.values())
misses = sum(sum(d.stats.cache_misses.values()) for d in rn._SER.values())
print(hits, misses, hashlib.md5(open(sys.argv[2] + "/trajectory.txt", "rb").read()).hexdigest())
"""


def test_fresh_compile_and_cached_kernels_give_the_same_run(tmp_path):
    """The run must not depend on whether numba compiled the kernels in this process or loaded
    them from its on-disk cache (the 1-thread kernels, the default on <= 2 CPUs; the parallel
    ones keep two helper calls, see raster_numba._SERIAL_HELPERS). Before the rasterizer's helpers were inlined in numba's IR
    (raster_numba._inline_opts) the first run after emptying the cache rounded differently in
    the last bit and this 12-frame run's trajectory differed (docs/missions.md, Reproducibility)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    dataset = write_dataset(tmp_path / "data" / "agent_0", 12)  # 8 frames did not show it
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(NUMBA_CACHE_DIR=str(tmp_path / "numba_cache"), CGSIM_RASTER_THREADS="1", PYTHONPATH=str(root))
    runs = []
    for i in range(2):  # 1: empty cache, everything compiled here; 2: everything loaded from it
        p = subprocess.run([sys.executable, "-c", _RUN_IN_CHILD, str(dataset), str(tmp_path / f"run{i}")],
                           cwd=root, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-2000:]
        hits, misses, digest = p.stdout.strip().splitlines()[-1].split()
        runs.append((int(hits), int(misses), digest))
    (h0, m0, d0), (h1, m1, d1) = runs
    assert m0 > 0 and h0 == 0      # the serial kernels (1 thread) were compiled in the first child
    assert h1 > 0 and m1 == 0      # ... and loaded from the cache in the second
    assert d0 == d1


def test_keyframe_template_tracking_and_scale_anchor_run_end_to_end(dataset, tmp_path):
    """tracking.gn_template="keyframe" with mapping.scale_anchor: the run tracks as well as the
    default on the synthetic path, and a world rescale carries the keyframe template with it."""
    from agents.agent import SlamAgent
    from cgsim.datasets import load_sequence
    from cgsim.models.depth import depth_model_from_config

    cfg = SlamConfig().replace(tracking={"gn_template": "keyframe"},
                               mapping={"iterations_per_keyframe": 8, "scale_anchor": True,
                                        "scale_anchor_min_keyframes": 1})
    m = run_slam(dataset, tmp_path / "run", cfg, depth_model="oracle", motion_prior="imu", progress=False,
                 record=False)
    assert m["ate_rmse_m"] < 0.03, m["ate_rmse_m"]   # measured 2.1 cm (default 2.6, oracle depth)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["tracking_template"] == "keyframe"
    sc = saved["scale_corrections"]                   # the anchor fired and metrics.json says so
    assert sc["count"] >= 1 and 0.8 < sc["product"] < 1.25 and sc["product"] != 1.0, sc
    # the same with the constant-velocity prior (it had no rescale: the first correction stopped the run)
    m_cv = run_slam(dataset, tmp_path / "run_cv", cfg, depth_model="oracle", motion_prior="constant-velocity",
                    progress=False, record=False)
    assert m_cv["scale_corrections"]["count"] >= 1 and m_cv["ate_rmse_m"] < 0.05, m_cv["ate_rmse_m"]
    seq = load_sequence(dataset)
    cfg = cfg.replace(depth={"model": "oracle"})
    agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, depth_model_from_config(cfg.depth), motion_prior="imu")
    T = None
    for i in range(len(seq)):
        T = agent.process(seq.frame(i), seq.ground_truth(i))
    # the anchor fired at the second keyframe (the map's render bias against exact depth)
    assert len(agent.keyframes) >= 2 and agent.scale_corrections, agent.scale_corrections
    assert all(0.8 < c["scale"] < 1.25 for c in agent.scale_corrections)
    kt = agent._kf_template
    assert kt is not None and kt.mask.any()
    T2 = agent._apply_scale_correction(1.1, T)
    np.testing.assert_allclose(T2[:3, 3], 1.1 * T[:3, 3])
    np.testing.assert_allclose(agent._kf_template.T_world_kf[:3, 3], 1.1 * kt.T_world_kf[:3, 3])
    np.testing.assert_allclose(agent._kf_template.depth, 1.1 * kt.depth, rtol=1e-6)
    np.testing.assert_array_equal(agent._kf_template.mask, kt.mask)


@pytest.mark.parametrize("preempt", [False, True])
def test_threaded_mapping_runs_every_keyframe_and_accounts_for_its_schedules(dataset, tmp_path, preempt):
    """mapping.threaded (and threaded_preempt, real time): the run tracks the synthetic path as the
    synchronous one does, and metrics.json accounts for every keyframe's schedule: started ones
    plus dropped ones equal the keyframes, completed <= started, and without preemption every
    schedule runs its full iterations_per_keyframe steps."""
    n_it = 8
    cfg = SlamConfig().replace(mapping={"iterations_per_keyframe": n_it, "threaded": True,
                                        "threaded_preempt": preempt})
    m = run_slam(dataset, tmp_path / "run", cfg, depth_model="oracle", motion_prior="imu", progress=False,
                 record=False)
    assert m["ate_rmse_m"] < 0.05, m["ate_rmse_m"]
    ms = json.loads((tmp_path / "run" / "metrics.json").read_text())["mapping_schedules"]
    assert ms["preempt"] is preempt
    n_thread = m["keyframes"]  # every keyframe, the first included, is queued for the thread
    assert ms["schedules"] + ms["dropped"] == n_thread, ms
    assert ms["completed"] <= ms["schedules"] and ms["steps"] <= n_it * ms["schedules"]
    if not preempt:
        assert ms["dropped"] == 0 and ms["completed"] == n_thread and ms["steps"] == n_it * n_thread, ms
    else:
        # finish() waits for the last schedule, which nothing preempts
        assert ms["completed"] >= 1 and ms["steps"] >= n_it, ms


def test_deferred_insertion_gives_the_same_run_and_joins_every_keyframe(dataset, tmp_path):
    """mapping.deferred_insertion: the keyframe insertion runs after process() returns and the next
    frame joins it, so the estimate is the one without it. With no mapping steps the threaded run
    is deterministic, and the trajectories must agree to the bit, the scale anchor's rescales
    included (deferred to the next frame). Every keyframe's insertion is joined once."""
    base = {"tracking": {"gn_template": "keyframe", "gn_keyframe_depth": "estimate"},
            "mapping": {"iterations_per_keyframe": 0, "threaded": True, "scale_anchor": True,
                        "scale_anchor_min_keyframes": 1}}
    runs = {}
    for deferred in (False, True):
        d = {"tracking": base["tracking"], "mapping": {**base["mapping"], "deferred_insertion": deferred}}
        out = tmp_path / f"deferred_{deferred}"
        runs[deferred] = run_slam(dataset, out, SlamConfig.from_dict(d), depth_model="oracle", motion_prior="imu",
                                  progress=False, record=False)
    a, b = tmp_path / "deferred_False", tmp_path / "deferred_True"
    assert runs[True]["scale_corrections"]["count"] >= 1  # the deferred anchor was exercised
    assert runs[True]["scale_corrections"] == runs[False]["scale_corrections"]
    for name in ("trajectory.txt", "keyframes.txt"):
        assert (a / name).read_text() == (b / name).read_text(), name
    waits = runs[True]["timing"]["insertion_wait"]["calls"]
    assert waits == runs[True]["keyframes"] and "insertion_wait" not in runs[False]["timing"]
    # with mapping steps (timing-dependent): still a sound run, keyframe frames on their keyframes
    d = {"tracking": base["tracking"], "mapping": {**base["mapping"], "iterations_per_keyframe": 8,
                                                   "threaded_preempt": True, "deferred_insertion": True}}
    m = run_slam(dataset, tmp_path / "live", SlamConfig.from_dict(d), depth_model="oracle", motion_prior="imu",
                 progress=False, record=False, stream_rate=1.0)
    assert m["ate_rmse_m"] < 0.05, m["ate_rmse_m"]
    t, T = read_tum_trajectory(tmp_path / "live" / "trajectory.txt")
    tk, Tk = read_tum_trajectory(tmp_path / "live" / "keyframes.txt")
    idx = np.searchsorted(t, tk)
    np.testing.assert_allclose(t[idx], tk, atol=1e-9)
    np.testing.assert_allclose(T[idx], Tk, atol=1e-6)  # a keyframe frame's pose is its keyframe's


def test_deferred_insertion_keeps_the_rescale_order_of_scale_init_and_the_anchor(dataset):
    """A motion_prior.scale_init rescale on a keyframe frame joins that frame's insertion, and the
    anchor then follows it in the same frame, in the synchronous order: same trajectory, same
    rescales. Returned poses agree on every frame that is not a keyframe (a keyframe frame's is
    from before its anchor when deferred)."""
    from agents.agent import SlamAgent
    from cgsim.models.depth import depth_model_from_config

    seq = load_sequence(dataset)
    out = {}
    for deferred in (False, True):
        cfg = SlamConfig.from_dict({"depth": {"model": "oracle"},
                                    "tracking": {"gn_template": "keyframe", "gn_keyframe_depth": "estimate"},
                                    "mapping": {"iterations_per_keyframe": 0, "threaded": True,
                                                "scale_anchor": True, "scale_anchor_min_keyframes": 1,
                                                "deferred_insertion": deferred}})
        agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, depth_model_from_config(cfg.depth), motion_prior="imu")
        fired = []

        def take(agent=agent, fired=fired):  # a scale_init estimate, on the second keyframe frame
            kfs = sum(r.is_keyframe for r in agent.records)
            if kfs == 2 and agent.records[-1].is_keyframe and not fired:
                fired.append(len(agent.records) - 1)
                return 1.05
            return None

        agent.prior.take_scale_correction = take
        poses = [agent.process(seq.frame(i), seq.ground_truth(i)) for i in range(len(seq))]
        agent.finish()
        assert fired, "the test's scale_init rescale never fired"
        out[deferred] = (agent.trajectory[1], agent.scale_corrections, poses, [r.is_keyframe for r in agent.records])
    (Ta, sca, pa, kfa), (Tb, scb, pb, kfb) = out[False], out[True]
    assert kfa == kfb and sca == scb and len(sca) >= 2, (sca, scb)
    np.testing.assert_array_equal(Ta, Tb)
    for i, is_kf in enumerate(kfa):
        if not is_kf:
            np.testing.assert_array_equal(pa[i], pb[i], err_msg=f"frame {i}")


def test_a_failed_deferred_insertion_is_raised_on_the_next_frame(dataset):
    """An error inside the helper thread is not lost: the next process() re-raises it."""
    from agents.agent import SlamAgent
    from cgsim.models.depth import depth_model_from_config

    seq = load_sequence(dataset)
    cfg = SlamConfig().replace(depth={"model": "oracle"},
                               mapping={"threaded": True, "deferred_insertion": True, "iterations_per_keyframe": 0})
    agent = SlamAgent(cfg, seq.intrinsics, seq.T_cam_imu, depth_model_from_config(cfg.depth), motion_prior="imu")
    agent.process(seq.frame(0), seq.ground_truth(0))

    def broken(kf, optimize=True):
        raise RuntimeError("seeding failed")

    agent.mapper.add_keyframe = broken
    agent.force_keyframe()
    with pytest.raises(RuntimeError, match="seeding failed"):
        for i in range(1, len(seq)):
            agent.process(seq.frame(i), seq.ground_truth(i))
    assert agent._insertion is None and agent._claims == 0 and not agent._claim_event.is_set()
    # the keyframe frame whose insertion failed left no record pointing at a missing keyframe
    assert all(r.ref_kf < len(agent.keyframes) for r in agent.records)
    assert len(agent.trajectory[1]) == len(agent.records)


def test_stream_rate_paces_the_frames_and_reports_whether_the_agent_kept_up(dataset, tmp_path):
    """run_slam(stream_rate=R) feeds frame i no earlier than (t_i - t_0) / R after the start, so
    the run lasts at least the stream's span; metrics.json carries the pacing and the lag count.
    A synchronous run's trajectory does not depend on the pacing."""
    cfg = SlamConfig().replace(mapping={"iterations_per_keyframe": 4})
    paced = run_slam(dataset, tmp_path / "paced", cfg, depth_model="oracle", motion_prior="imu", progress=False,
                     record=False, stream_rate=0.5)  # 8 frames 0.1 s apart at half speed: >= 1.4 s
    assert paced["seconds"] >= 0.7 / 0.5 - 1e-3
    st = json.loads((tmp_path / "paced" / "metrics.json").read_text())["stream"]
    assert st["rate"] == 0.5 and 0 <= st["frames_late_after_1s"] <= st["frames_late"] <= 7
    assert 0.0 < st["latency_median_s"] <= st["latency_p90_s"] <= st["latency_max_s"] and st["max_lag_s"] >= 0.0
    free = run_slam(dataset, tmp_path / "free", cfg, depth_model="oracle", motion_prior="imu", progress=False,
                    record=False)
    assert free["stream"] is None
    assert (tmp_path / "paced" / "trajectory.txt").read_text() == (tmp_path / "free" / "trajectory.txt").read_text()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="stream_rate"):
            run_slam(dataset, tmp_path / "bad", cfg, progress=False, record=False, stream_rate=bad)
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    empty = run_slam(dataset, tmp_path / "empty", cfg, depth_model="oracle", progress=False, record=False,
                     max_frames=0, stream_rate=1.0)  # nothing to pace: the stats say so, no crash
    assert empty["stream"]["frames_late"] == 0 and np.isnan(empty["stream"]["latency_median_s"])


class _StubMapper:
    """Stands in for Mapper in the preemption test: each step sleeps, so a claim lands mid-schedule."""

    def __init__(self, step_s=0.01):
        from types import SimpleNamespace
        self.stats = SimpleNamespace(steps=0)
        self.step_s = step_s
        self.calls = []  # steps requested per optimize() call

    def optimize(self, iterations, step_hook=None, should_stop=None):
        import time
        self.calls.append(iterations)
        for _ in range(iterations):
            time.sleep(self.step_s)
            self.stats.steps += 1
            if should_stop is not None and should_stop():
                break
        return 0.0


def test_preemption_cuts_resumes_and_drops_schedules():
    """The mapping thread's loop with mapping.threaded_preempt, on a stub mapper whose steps take
    10 ms: a claim of the map lock cuts the running schedule after its step; with no newer
    keyframe the rest of it runs afterwards (the steps add up, the schedule completes); when two
    keyframes were queued meanwhile the older one is dropped and only the newest is mapped.
    Without preemption the same claim waits for the whole schedule."""
    import time

    from agents.agent import SlamAgent
    from cgsim.types import CameraIntrinsics

    intr = CameraIntrinsics.from_fov(64, 48, 60.0)
    n = 20
    for preempt in (True, False):
        cfg = SlamConfig().replace(mapping={"threaded": True, "threaded_preempt": preempt,
                                            "iterations_per_keyframe": n})
        agent = SlamAgent(cfg, intr, np.eye(4), None, motion_prior="constant-velocity")
        agent.mapper = _StubMapper()
        agent._queue.append("kf0")
        agent._start_worker()
        time.sleep(0.05)                         # ~5 steps into kf0's schedule
        t0 = time.perf_counter()
        with agent._map_lock():                  # what a keyframe insertion does
            waited = time.perf_counter() - t0
        time.sleep(0.03)
        with agent._map_lock():                  # two keyframes arrive while the thread waits
            agent._queue += ["kf1", "kf2"]
            time.sleep(0.03)
        agent._start_worker()                    # as _insert_keyframe does (a no-op if it still runs)
        agent.finish()
        st = agent.preempt_stats
        if preempt:
            assert waited < 0.05, waited        # one step, not the 20-step schedule
            # kf0: cut at the first claim, resumed, cut again; kf1 dropped; kf2 mapped in full
            assert st["dropped"] == 1 and st["schedules"] == 2, st
            assert st["completed"] == 1 and agent.mapper.calls[-1] == n, (st, agent.mapper.calls)
            assert len(agent.mapper.calls) >= 3 and agent.mapper.stats.steps < 2 * n
        else:
            assert waited > 0.08, waited         # the rest of kf0's schedule (~15 steps)
            assert st["dropped"] == 0 and st["schedules"] == 3 and st["completed"] == 3, st
            assert agent.mapper.stats.steps == 3 * n and agent.mapper.calls == [n, n, n]
        assert not agent._claim_event.is_set() and agent._claims == 0 and agent._worker is None


def test_a_run_stopped_by_a_bad_frame_keeps_and_scores_the_frames_before_it(dataset, tmp_path, capsys):
    """A damaged image half-way (or a model error, or Ctrl-C) used to leave only config.yaml:
    now the frames tracked before it are written and scored, metrics.json says where and why
    it stopped, and the CLI names the frame and the file in one line (exit status 1)."""
    import shutil

    from cgsim.cli.main import main as cli

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    victim = bad / "rgb" / "0.500000.png"
    victim.write_bytes(b"")  # frame 5 of 8
    out = tmp_path / "run"
    rc = cli(["slam", "--dataset", str(bad), "--out", str(out), "--depth-model", "oracle", "--quiet",
              "--config", str(_write_cfg(tmp_path))])
    err = capsys.readouterr().err
    assert rc == 1 and "stopped at frame 5" in err and "0.500000.png" in err and "5 frames" in err, err
    assert "Traceback" not in err
    t, T = read_tum_trajectory(out / "trajectory.txt")
    np.testing.assert_allclose(t, 0.1 * np.arange(5), atol=1e-6)
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["frames"] == 5 and saved["stopped"]["at_frame"] == 5
    assert "0.500000.png" in saved["stopped"]["reason"]
    assert np.isfinite(saved["ate_rmse_m"]) and (out / "map.ply").is_file()
    # a run that completes says so
    ok = run_slam(dataset, tmp_path / "ok", SlamConfig.from_yaml(_write_cfg(tmp_path)), depth_model="oracle",
                  progress=False, record=False)
    assert ok["stopped"] is None and ok["frames"] == 8


def _write_cfg(tmp_path):
    p = tmp_path / "cfg.yaml"
    p.write_text("mapping:\n  iterations_per_keyframe: 4\n")
    return p


def test_the_cli_keeps_the_configs_depth_model_and_motion_prior_unless_told(dataset, tmp_path, capsys):
    """--depth-model / --motion-prior used to default to simulated / imu and so replaced what a
    --config file chose, without a word."""
    from cgsim.cli.main import main as cli

    cfg = tmp_path / "c.yaml"
    cfg.write_text("depth: {model: oracle}\nmotion_prior: {kind: constant_velocity}\n"
                   "mapping: {iterations_per_keyframe: 2}\n")
    base = ["slam", "--dataset", str(dataset), "--quiet", "--max-frames", "3", "--config", str(cfg)]
    assert cli(base + ["--out", str(tmp_path / "a")]) == 0
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert (m["depth_model"], m["motion_prior"]) == ("oracle", "constant_velocity")
    assert cli(base + ["--out", str(tmp_path / "b"), "--depth-model", "simulated", "--motion-prior", "imu"]) == 0
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert (m["depth_model"], m["motion_prior"]) == ("simulated", "imu")
    cfg.write_text("depth: {model: nonsense}\n")
    assert cli(base + ["--out", str(tmp_path / "c")]) == 2
    assert "nonsense" in capsys.readouterr().err


def test_what_the_loader_assumed_is_said_and_kept(dataset, tmp_path, capsys):
    import shutil

    from cgsim.cli.main import main as cli

    d = tmp_path / "no_imu"
    shutil.copytree(dataset, d)
    shutil.rmtree(d / "imu0")
    (d / "accelerometer.txt").unlink()
    assert cli(["slam", "--dataset", str(d), "--out", str(tmp_path / "o"), "--quiet", "--max-frames", "3",
                "--depth-model", "oracle", "--config", str(_write_cfg(tmp_path))]) == 0
    err = capsys.readouterr().err
    assert "note: no IMU data" in err and "predicts with constant velocity" in err, err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert any("constant velocity" in n for n in m["dataset_notes"])


def test_a_paced_run_stopped_after_a_frames_pose_keeps_that_frame_and_its_stream_stats(dataset, tmp_path,
                                                                                        monkeypatch):
    """A failure after frame 3's pose exists (here in the recorder) keeps frame 3 in the outputs,
    says the run stopped before frame 4, and the stream statistics cover the frames they can."""
    import agents.runner as runner

    real = runner._Recorder.frame

    def failing(self, i, *a, **k):
        if i == 3:
            raise OSError("disk full (simulated)")
        return real(self, i, *a, **k)

    monkeypatch.setattr(runner._Recorder, "frame", failing)
    with pytest.raises(runner.SlamRunStopped, match="stopped at frame 4.*disk full"):
        run_slam(dataset, tmp_path / "o", SlamConfig.from_yaml(_write_cfg(tmp_path)), depth_model="oracle",
                 progress=False, stream_rate=50.0)
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["frames"] == 4 and m["stopped"] == {"at_frame": 4, "reason": "disk full (simulated)"}
    assert m["stream"]["rate"] == 50.0 and np.isfinite(m["stream"]["latency_median_s"])
    t, _ = read_tum_trajectory(tmp_path / "o" / "trajectory.txt")
    assert len(t) == 4


def test_run_slam_on_a_missing_dataset_leaves_no_output_folder(tmp_path):
    from agents.runner import run_slam
    from cgsim.datasets import DatasetFormatError

    with pytest.raises(DatasetFormatError, match="not a folder"):
        run_slam(tmp_path / "nope", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_a_run_on_a_relative_dataset_path_is_scored_from_any_folder(dataset, tmp_path, monkeypatch):
    """metrics.json named the dataset as given; from another working folder `cgsim eval OUT`
    said the relative path "is not a folder here"."""
    from cgsim.eval import score_slam_output

    monkeypatch.chdir(dataset.parent)
    cfg = SlamConfig().replace(mapping={"iterations_per_keyframe": 2})
    m = run_slam(dataset.name, tmp_path / "run", cfg, progress=False, max_frames=4, record=False)
    assert m["dataset"] == str(dataset)
    monkeypatch.chdir(tmp_path)
    scores = score_slam_output(tmp_path / "run")
    assert scores["ate_rmse_m"] == pytest.approx(m["ate_rmse_m"], abs=1e-6)


def test_a_project_folder_moved_with_its_runs_is_still_scored(dataset, tmp_path):
    """metrics.json names the dataset absolutely and relative to the output: when both move
    together, the relative one finds it."""
    import shutil

    from cgsim.eval import score_slam_output

    proj = tmp_path / "proj"
    shutil.copytree(dataset, proj / "data" / dataset.name)
    cfg = SlamConfig().replace(mapping={"iterations_per_keyframe": 2})
    m = run_slam(proj / "data" / dataset.name, proj / "runs" / "a", cfg, progress=False, max_frames=4, record=False)
    assert m["dataset_relative"] == f"../../data/{dataset.name}"
    moved = tmp_path / "elsewhere"
    shutil.move(proj, moved)
    scores = score_slam_output(moved / "runs" / "a")
    assert scores["ate_rmse_m"] == pytest.approx(m["ate_rmse_m"], abs=1e-6)


def test_run_slam_keeps_the_configs_models_unless_told(dataset, tmp_path):
    """depth_model / motion_prior None (the default) keep the config's: a config asking for
    constant velocity and oracle depth runs with them (it used to run simulated + IMU)."""
    cfg = SlamConfig.from_dict({"motion_prior": {"kind": "constant_velocity"}, "depth": {"model": "oracle"},
                                "mapping": {"iterations_per_keyframe": 2}})
    m = run_slam(dataset, tmp_path / "cfg", cfg, progress=False, max_frames=4, record=False)
    assert m["motion_prior"] == "constant_velocity" and m["depth_model"] == "oracle"
    saved = SlamConfig.from_yaml(tmp_path / "cfg" / "config.yaml")
    assert saved.motion_prior.kind == "constant_velocity" and saved.depth.model == "oracle"
    m = run_slam(dataset, tmp_path / "arg", cfg, depth_model="simulated", motion_prior="imu", progress=False,
                 max_frames=4, record=False)
    assert m["motion_prior"] == "imu" and m["depth_model"] == "simulated"
