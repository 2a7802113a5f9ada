"""ablate / sweep plumbing: the variant registry, Ray's clear error, a real (spawned) sweep job."""

from __future__ import annotations

import csv
import importlib.util
import math

import numpy as np
import pytest

from cgsim.mission import load_mission
from cgsim.mission.ablate import ABLATIONS, AblationUnavailable, register_ablation, variants
from cgsim.mission.sweep import Job, SweepError, run_jobs, run_sweep, write_table


def test_ablation_families_and_variants():
    spec = load_mission("tiny")
    assert {"imu", "dynamic-kf", "packet-loss", "depth-model", "realism"} <= set(ABLATIONS)
    v = dict(variants(spec, "imu"))
    assert v["constant velocity"].slam_config().motion_prior.kind == "constant_velocity"
    paper = v["constant velocity, no pose term (the paper's)"].slam_config()
    assert paper.motion_prior.kind == "constant_velocity" and paper.tracking.gn_motion_prior_sigma_translation_m == 0.0
    assert v["constant velocity"].slam_config().tracking.gn_motion_prior_sigma_translation_m > 0
    assert v["IMU pre-integration"].slam_config().tracking.gn_motion_prior_sigma_rotation_rad > 0  # untouched
    loss = variants(spec, "packet-loss")
    assert [lbl for lbl, _ in loss] == ["loss 0%", "loss 10%", "loss 30%", "loss 50%"]
    for (_, s), p in zip(loss, (0.0, 0.1, 0.3, 0.5)):
        assert s.network.link_config("agent_1", "up").loss == p  # the mission's own 10% on agent_1 is replaced
    assert dict(variants(spec, "depth-model"))["oracle depth"].models.depth == "oracle"
    assert not dict(variants(spec, "dynamic-kf"))["dynamic KF off"].collab.dynamic_keyframing


def test_realism_variants_are_the_presets():
    if importlib.util.find_spec("cgsim.sim.realism") is None:
        with pytest.raises(AblationUnavailable, match="not available yet"):
            variants(load_mission("tiny"), "realism")
        return
    from cgsim.mission.deterministic import world_configs
    from cgsim.sim.realism import knob_preset_names, list_presets

    v = variants(load_mission("tiny"), "realism")
    assert [s.realism for _, s in v] == list_presets() + knob_preset_names()  # presets, then each knob alone
    assert world_configs(v[-1][1])[0][0].preset == knob_preset_names()[-1]


def test_registry_is_extensible():
    register_ablation("seed-twice", "two seeds", lambda s: [("s0", s), ("s1", s.with_(seed=1))])
    try:
        assert [lbl for lbl, _ in variants(load_mission("tiny"), "seed-twice")] == ["s0", "s1"]
    finally:
        ABLATIONS.pop("seed-twice")


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # "import ray" raises ImportError, installed or not
    with pytest.raises(SweepError, match="pip install ray"):
        run_sweep(["tiny"], 1, tmp_path, ray_address="auto")


@pytest.mark.slow
def test_sweep_on_a_local_ray_instance_matches_the_local_run(tmp_path):
    pytest.importorskip("ray")
    spec = load_mission("tiny", duration_s=0.8)
    ray_rows = run_jobs([Job("tiny ray", spec, str(tmp_path / "ray"), report=False)], ray_address="local",
                        progress=False)
    local_rows = run_jobs([Job("tiny local", spec, str(tmp_path / "local"), report=False)], progress=False)
    assert ray_rows[0]["status"] == "ok", ray_rows[0]
    # the mission is deterministic: a Ray worker reproduces the in-process run exactly
    for k in ("agents", "keyframes", "global_ate_rmse_m", "bytes_up_total"):
        a, b = ray_rows[0][k], local_rows[0][k]
        assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), (k, a, b)
    assert ray_rows[0]["keyframes"] >= 2
    import ray
    assert not ray.is_initialized()  # the sweep shut down the instance it started


def test_ray_bad_address_is_a_clear_error(tmp_path):
    pytest.importorskip("ray")
    with pytest.raises(SweepError, match="cannot connect to a Ray cluster"):
        run_jobs([Job("x", load_mission("tiny", duration_s=0.5), str(tmp_path / "x"), report=False)],
                 ray_address="127.0.0.1:1", progress=False)


def test_table_writes_csv_and_markdown(tmp_path):
    rows = [{"label": "a", "status": "ok", "global_ate_rmse_m": 0.1, "bytes_up_total": 2000},
            {"label": "b", "status": "error", "error": "boom"}]
    c, m, md = write_table(rows, tmp_path)
    assert list(csv.DictReader(open(c)))[1]["error"] == "boom"
    assert "| a | ok | 10 |" in md and "boom" in md and m.read_text() == md


@pytest.mark.slow
def test_sweep_job_runs_in_a_spawned_worker(tmp_path):
    spec = load_mission("tiny", duration_s=0.8)
    jobs = [Job("tiny-short seed 0", spec, str(tmp_path / "s0"), report=False),
            Job("broken", spec.with_(scene="apartment-notanumber"), str(tmp_path / "bad"), report=False)]
    rows = run_jobs(jobs, workers=2, progress=False)
    assert rows[0]["status"] == "ok", rows[0]
    assert rows[0]["agents"] == 2 and rows[0]["keyframes"] >= 2
    assert rows[1]["status"] == "error" and "apartment-notanumber" in rows[1]["error"]


def test_rescore_imu_scale_handles_old_damaged_and_truncated_imu_files(tmp_path):
    """agents/<name>/imu0 is optional (older runs): None without it; a damaged or truncated file
    is reported as an error, never scored on part of the run, and never raised."""
    import numpy as np

    from cgsim.datasets import write_euroc_imu
    from cgsim.mission.rescore import _imu_scale
    from cgsim.types import ImuSamples

    t = np.arange(0.0, 3.0 + 1e-9, 0.1)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = t
    cam = {"T_cam_imu": np.eye(4).tolist()}
    d = tmp_path / "agent_0"
    d.mkdir()
    assert _imu_scale(d, t, T, cam) is None                          # no imu0: an older run
    ti = np.arange(0.0, 3.0 + 1e-9, 0.005)
    imu = ImuSamples(ti, np.tile([0.0, 0.0, 9.81], (len(ti), 1)), np.zeros((len(ti), 3)))
    write_euroc_imu(d / "imu0" / "data.csv", imu)
    assert set(_imu_scale(d, t, T, cam)) >= {"scale", "std"}         # a whole file is scored
    assert _imu_scale(d, t, T, {}) is None                           # no T_cam_imu in run.json
    text = (d / "imu0" / "data.csv").read_text().splitlines()
    (d / "imu0" / "data.csv").write_text("\n".join(text[: len(text) // 2]) + "\n")
    r = _imu_scale(d, t, T, cam)
    assert set(r) == {"error"} and "covers" in r["error"], r         # truncated: refused
    (d / "imu0" / "data.csv").write_bytes(b"\x00\xffnot a csv\n1,2\n")
    r = _imu_scale(d, t, T, cam)
    assert set(r) == {"error"}, r                                    # garbage: said, not raised


def test_agent_table_shows_both_scales_and_says_why_one_is_missing():
    from cgsim.mission.report import AGENT_COLUMNS, compare_table, metrics_table

    ok = {"scale": 0.9812, "std": 0.0412, "lam": 1.019}
    m = {"agents": {"a": {"sim3_scale": 0.975, "imu_scale": ok},
                    "b": {"sim3_scale": 1.02, "imu_scale": {"error": "imu0/data.csv: truncated"}},
                    "c": {"imu_scale": None},
                    "d": {"imu_scale": {"scale": math.nan, "std": math.nan}}}}
    lines = metrics_table(m).splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]}
    i, j = header.index("Sim3 scale"), header.index("IMU scale")
    assert rows["a"][i] == "0.975" and rows["a"][j] == "0.981 ± 0.041"
    assert rows["b"][j] == "error" and rows["c"][j] == "-" and rows["c"][i] == "-"
    assert rows["d"][j] == "n/a"  # unobservable: the check's NaN
    # the compare table keeps its six per-agent rows (ATE ... SSIM), not the scale strings
    assert "IMU scale" not in compare_table({"r1": m, "r2": m}) and len(AGENT_COLUMNS) >= 8


def test_agent_table_shows_the_scale_bound():
    from cgsim.mission.report import compare_table, metrics_table

    m = {"agents": {"a": {"scale_bound": {"bound": 0.0057, "sigmas": 2.78}},
                    "b": {"scale_bound": {"error": "ValueError: t must strictly increase"}},
                    "c": {"scale_bound": None},
                    "d": {"scale_bound": {"bound": 0.0057, "sigmas": math.nan}}}}
    lines = metrics_table(m).splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip("|").split("|")] for ln in lines[2:]}
    k = header.index("scale bound")
    assert rows["a"][k] == "0.57 %, 2.8σ" and rows["b"][k] == "error" and rows["c"][k] == "-"
    assert rows["d"][k] == "0.57 %"
    assert "scale bound" not in compare_table({"r1": m, "r2": m})


def test_mission_scale_bound_from_the_run_folder(tmp_path):
    """score_run's per-agent scale_bound: the agent's ground truth, the world's IMU noise and the
    simulated depth model's errors over its depth calls (run_scale_bound on the same inputs);
    None without mission.yaml or with a noise-free IMU, a reason for a damaged ground truth."""
    from cgsim.datasets import write_tum_trajectory
    from cgsim.eval.scale_observability import run_scale_bound
    from cgsim.mission.rescore import _agent_scale_bound, _run_spec
    from cgsim.mission.spec import load_mission
    from cgsim.models.depth import SimulatedDepthParams
    from cgsim.types import ImuNoise

    t = np.arange(40) * 0.1
    s = np.clip(t - 0.8, 0.0, 1.5)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = 0.5 * s ** 2 + 1.5 * np.clip(t - 2.3, 0.0, None)
    T[:, 2, 3] = 1.5 + 0.015 * np.sin(2 * np.pi * 1.8 * t)
    (tmp_path / "gt").mkdir()
    write_tum_trajectory(tmp_path / "gt" / "agent_0.txt", t, T)
    assert _run_spec(tmp_path) is None                                   # no mission.yaml: no bound
    (tmp_path / "mission.yaml").write_text(
        "name: x\nscene: apartment\nagents:\n  - {name: agent_0, profile: room-tour}\n"
        "  - {name: agent_1, profile: room-tour, imu_noise: false}\n"
        "models: {depth: simulated, depth_options: {scale_sigma: 0.03}}\n")
    spec = _run_spec(tmp_path)
    assert spec is not None and spec.agents[0].name == "agent_0"
    sb = _agent_scale_bound(tmp_path, "agent_0", {"depth_calls": 20}, {"sim3_scale": 1.01}, spec)
    nz = ImuNoise()
    ref = run_scale_bound(t, T, accel_noise_density=nz.accel_noise_density, gyro_noise_density=nz.gyro_noise_density,
                          accel_random_walk=nz.accel_random_walk, depth_sigma=0.03,
                          depth_rho=SimulatedDepthParams().scale_correlation, depth_calls=20, sim3_scale=1.01)
    assert sb.keys() == ref.keys() and sb["depth_calls"] == 20 and 0 < sb["fused_along_std"] < sb["depth_std"]
    for k, v in ref.items():                     # the file holds the poses to 1e-9 m
        assert sb[k] == (pytest.approx(v, rel=1e-6) if isinstance(v, float) else v), k
    assert _agent_scale_bound(tmp_path, "agent_1", {"depth_calls": 20}, {"sim3_scale": 1.01}, spec) is None
    assert _agent_scale_bound(tmp_path, "agent_0", {}, {"sim3_scale": float("nan")}, spec) is None
    (tmp_path / "gt" / "agent_0.txt").write_text("0.0 0 0 0 0 0 0 1\n0.0 1 0 0 0 0 0 1\n")  # repeated stamp
    assert "error" in _agent_scale_bound(tmp_path, "agent_0", {}, {"sim3_scale": 1.01}, spec)
    assert load_mission(tmp_path / "mission.yaml").models.depth_options == {"scale_sigma": 0.03}
