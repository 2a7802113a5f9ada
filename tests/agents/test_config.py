import re

import pytest

from agents.config import ConfigError, SlamConfig, load_config, save_config


def test_defaults_follow_the_paper_table():
    c = SlamConfig()
    m, k, t = c.mapping, c.keyframe, c.tracking
    assert (m.lambda_color, m.lambda_ssim, m.lambda_depth) == (0.75, 0.2, 0.05)
    assert (m.lr_cam_translation, m.lr_cam_rotation) == (0.001, 0.003)
    assert (m.lr_colors, m.lr_opacity, m.lr_scaling, m.lr_rotation) == (0.0025, 0.05, 0.001, 0.001)
    assert (m.densify_interval, m.prune_interval, m.max_steps) == (40, 50, 30000)
    assert (k.covisibility_threshold, k.min_interval, k.max_interval) == (0.9, 2, 5)
    assert (t.lambda_depth, t.opacity_threshold) == (0.001, 0.99)
    # ours, beyond the table: the metric depth term in mapping (docs/slam.md, session 5)
    assert m.lambda_depth_metric == 0.1


def test_round_trip_dict_and_yaml(tmp_path):
    c = SlamConfig().replace(tracking={"method": "adam", "iterations": 7},
                             motion_prior={"bias_gyro": (0.1, 0.2, 0.3)}, depth={"options": {"scale_sigma": 0.1}})
    assert SlamConfig.from_dict(c.to_dict()) == c
    save_config(c, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml") == c
    assert SlamConfig.from_yaml(tmp_path / "c.yaml") == c


@pytest.mark.parametrize("d, where", [
    ({"tracking": {"iteratons": 3}}, "tracking.iteratons"),
    ({"bogus": 1}, "bogus"),
    ({"tracking": {"iterations": "many"}}, "tracking.iterations"),
    ({"tracking": {"iterations": 2.5}}, "tracking.iterations"),
    ({"mapping": {"bundle_adjust": "yes"}}, "mapping.bundle_adjust"),
    ({"tracking": {"method": "sgd"}}, "tracking.method"),
    ({"motion_prior": {"bias_gyro": [0, 0]}}, "motion_prior.bias_gyro"),
    ({"keyframe": {"min_interval": 6, "max_interval": 5}}, "max_interval"),
    ({"mapping": 3}, "mapping"),
    ({"mapping": {"lambda_depth_metric": -0.1}}, "mapping.lambda_depth_metric"),
    ({"mapping": {"lambda_depth": float("nan")}}, "mapping.lambda_depth"),
    ({"tracking": {"gn_edge_test": "sobel"}}, "tracking.gn_edge_test"),
])
def test_bad_fields_are_named(d, where):
    with pytest.raises(ConfigError, match=where.replace(".", r"\.")):
        SlamConfig.from_dict(d)


def test_a_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_yaml_error_names_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("tracking:\n  nope: 1\n")
    with pytest.raises(ConfigError, match="bad.yaml.*tracking.nope"):
        load_config(p)


@pytest.mark.parametrize("d, message", [
    ({"tracking": {"iterations": -5}}, "tracking.iterations: must be a finite number >= 0"),
    ({"mapping": {"lr_means": -1.0}}, "mapping.lr_means: must be a finite number >= 0"),
    ({"tracking": {"gn_huber_delta": float("nan")}}, "tracking.gn_huber_delta"),
    ({"motion_prior": {"velocity_smoothing": 7}}, "motion_prior.velocity_smoothing: must be in [0, 1]"),
    ({"motion_prior": {"gravity_magnitude": 0.0}}, "motion_prior.gravity_magnitude: must be > 0"),
    ({"tracking": {"gn_levels": 0}}, "tracking.gn_levels: must be >= 1"),
    ({"mapping": {"depth_min_m": 5.0, "depth_max_m": 1.0}}, "mapping.depth_max_m: must be above"),
    ({"torch_threads": -4}, "torch_threads"),
    ({"tracking": {"gn_motion_prior_sigma_translation_m": -0.1}}, "gn_motion_prior_sigma_translation_m"),
])
def test_numbers_out_of_range_are_named(d, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        SlamConfig.from_dict(d)


def test_zero_mapping_steps_and_biases_below_zero_stay_allowed():
    # 0 = off for the densify / prune intervals and max_steps; init_flat_ratio >= 1 = isotropic
    c = SlamConfig.from_dict({"mapping": {"iterations_per_keyframe": 0, "densify_interval": 0, "prune_interval": 0,
                                          "max_steps": 0, "init_flat_ratio": 1.5}, "torch_threads": 0,
                              "motion_prior": {"bias_accel": [-0.05, 0.0, 0.02]}})
    assert c.mapping.iterations_per_keyframe == 0 and c.motion_prior.bias_accel[0] == -0.05
    # the server's alignment config is built by the same from_dict, and a cosine threshold may be < 0
    from agents.config import from_dict
    from server.align_config import AlignConfig

    a = from_dict(AlignConfig, {"candidates": {"min_similarity": -0.5}})
    assert a.candidates.min_similarity == -0.5


def test_render_backend_choices_are_the_rasterizers_backends():
    # the config keeps its own tuple so that reading a config does not import the rasterizer
    from agents.config import _CHOICES
    from cgsim.splat.rasterize import BACKENDS

    assert _CHOICES[("SlamConfig", "render_backend")] == BACKENDS
