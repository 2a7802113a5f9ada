"""Mission files: validation errors name the field; shipped missions load; resolved round trip."""

from __future__ import annotations

import copy

from pathlib import Path

import pytest

from cgsim.mission.spec import MissionError, list_missions, load_mission, parse_mission, save_mission

BASE = {"scene": "apartment", "agents": [{"profile": "square"}, {"profile": "room-tour"}]}


def bad(**changes):
    d = copy.deepcopy(BASE)
    d.update(changes)
    return d


@pytest.mark.parametrize("d, start", [
    (bad(agents=[{"profile": "square"}, {"profile": "sqare"}]), "agents[1].profile: unknown profile 'sqare'; known: "),
    (bad(scene="kitchen"), "scene: unknown scene 'kitchen'"),
    (bad(agents=[]), "agents: expected a non-empty list"),
    (bad(fps=-1), "fps: expected a number > 0"),
    (bad(camera={"width": 8}), "camera.width: expected an integer >= 16"),
    (bad(camera={"widht": 64}), "camera.widht: unknown field (did you mean 'width'?)"),
    (bad(agents=[{"name": "a"}, {"name": "a"}]), "agents[1].name: duplicate agent name 'a'"),
    (bad(agents=[{"name": "a"}, {"name": "../../ESCAPED"}]), "agents[1].name: must be a plain name"),
    (bad(agents=[{"name": "x/y"}]), "agents[0].name: must be a plain name"),
    (bad(agents=[{"name": ""}]), "agents[0].name"),
    (bad(slam={"depth": {"model": "oracle"}}), "slam.depth.model: 'oracle' disagrees with models.depth"),
    (bad(slam={"motion_prior": {"kind": "constant_velocity"}}), "slam.motion_prior.kind: 'constant_velocity' disagrees"),
    (bad(align={"view_aligner": "vggt"}), "align.view_aligner: 'vggt' disagrees"),
    (bad(models={"view_alignment_options": {"bogus": 1}}), "models.view_alignment_options: view aligner 'geometric': bad options"),
    (bad(models={"encoder_options": {"bogus": 1}}), "models.encoder_options: encoder 'vlad' takes no option(s) ['bogus']"),
    (bad(agents=[{"profile": "square", "start": {"x": 1}}]), "agents[0].start: needs x and y"),
    (bad(network={"default": {"loss": 1.5}}), "network.default.loss: expected a probability"),
    (bad(network={"links": {"agent_9": {"loss": 0.1}}}), "network.links.agent_9: unknown agent 'agent_9'"),
    (bad(network={"links": {"agent_0:sideways": {}}}), "network.links.agent_0:sideways: direction must be"),
    (bad(network={"default": {"bandwith_bps": 1e6}}), "network.default.bandwith_bps: unknown link field"),
    (bad(models={"depth": "magic"}), "models.depth: unknown depth model 'magic'; known: "),
    (bad(models={"encoder": "nope"}), "models.encoder: unknown encoder 'nope'"),
    (bad(models={"view_alignment": "nope"}), "models.view_alignment: unknown view aligner 'nope'"),
    (bad(slam={"tracking": {"iteratons": 3}}), "slam: "),
    (bad(align={"pose_iter": 3}), "align: "),
    (bad(seed=1.5), "seed: expected an integer"),
    (bad(color="red"), "color: unknown field"),
    (bad(collab={"match_threshold": 2}), "collab.match_threshold: expected a cosine similarity"),
    (bad(collab={"dense_interval": [3, 2]}), "collab.dense_interval: expected min <= max"),
    (bad(collab={"dense_interval": 2}), "collab.dense_interval: expected [min, max]"),
    (bad(collab={"dense_interval": [0, 2]}), "collab.dense_interval[0]: expected an integer >= 1"),
    (bad(imu_rate_hz=5, fps=10), "imu_rate_hz: must be >= fps"),
    (bad(realism="blurry"), "realism: "),
    (bad(models={"depth_on_server": "yes"}), "models.depth_on_server: expected true or false"),
    (bad(collab={"depth_timeout_s": 0}), "collab.depth_timeout_s: "),
])
def test_validation_errors_name_the_field(d, start):
    with pytest.raises(MissionError) as e:
        parse_mission(d)
    assert str(e.value).startswith(start), str(e.value)


def test_dense_interval_parses_and_defaults():
    assert parse_mission(bad()).collab.dense_interval == (1, 2)
    assert parse_mission(bad(collab={"dense_interval": [2, 3]})).collab.dense_interval == (2, 3)


def test_slam_override_error_names_the_dotted_field():
    with pytest.raises(MissionError, match=r"tracking\.iteratons"):
        parse_mission(bad(slam={"tracking": {"iteratons": 3}}))


def test_error_from_a_file_names_the_file(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text("scene: apartment\nagents:\n  - {profile: square}\n  - {profile: sqare}\n")
    with pytest.raises(MissionError) as e:
        load_mission(p)
    assert str(e.value).startswith(f"{p}: agents[1].profile: unknown profile 'sqare'")
    assert e.value.field == "agents[1].profile"


def test_unknown_mission_name_lists_the_shipped_ones():
    with pytest.raises(MissionError, match="shipped: .*tiny"):
        load_mission("no-such-mission")


def test_shipped_missions_load_by_name():
    names = list_missions()
    for n in ("office-desk", "hall-square+fast-straight", "hall-square+ego-centric", "hall-three-agents",
              "hall-two-squares", "apartment-two-agents", "apartment-four-agents", "tiny"):
        assert n in names
        spec = load_mission(n)
        assert spec.name == n and spec.agents
    assert len(load_mission("hall-three-agents").agents) == 3
    assert len(load_mission("apartment-four-agents").agents) == 4


def test_shipped_missions_are_package_data_and_the_root_folder_points_there():
    # a wheel install has no repository root: the missions must live inside the package
    from cgsim.mission.spec import missions_dir
    import cgsim
    pkg = Path(cgsim.__file__).resolve().parent
    assert missions_dir().resolve().is_relative_to(pkg)
    root = pkg.parent / "missions"
    if root.exists():  # a source checkout: missions/ is the same folder
        assert root.resolve() == missions_dir().resolve()


def test_network_links_and_burst_shorthand():
    spec = parse_mission(bad(network={"default": {"latency_s": 0.02, "bandwidth_bps": "5e6"},
                                      "links": {"agent_1:up": {"burst": {"rate": 0.2, "mean_len": 4}},
                                                "agent_0": {"loss": 0.3}}}))
    up1, down1 = spec.network.link_config("agent_1", "up"), spec.network.link_config("agent_1", "down")
    assert up1.latency_s == 0.02 and up1.bandwidth_bps == 5e6 and abs(up1.expected_loss - 0.2) < 1e-9
    assert down1.expected_loss == 0.0
    assert spec.network.link_config("agent_0", "down").loss == 0.3


def test_resolved_mission_round_trips(tmp_path):
    spec = load_mission("tiny")
    p = save_mission(spec, tmp_path / "mission.yaml")
    again = load_mission(p)
    assert again.slam_config() == spec.slam_config()
    assert again.align_config() == spec.align_config()
    assert again.network.link_config("agent_1", "up") == spec.network.link_config("agent_1", "up")
    assert [a.profile for a in again.agents] == [a.profile for a in spec.agents]
    assert again.slam_config().mapping.iterations_per_keyframe == 4


def test_import_cgsim_mission_does_not_import_agents_or_server():
    import subprocess
    import sys

    code = ("import sys, cgsim.mission, cgsim.mission.spec, cgsim.mission.deterministic, cgsim.mission.report, "
            "cgsim.mission.rescore, cgsim.mission.ablate, cgsim.mission.sweep, cgsim.mission.distributed; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('agents', 'server')]; print(bad); "
            "sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr

