"""Depth on the server: image up (DepthRequest), depth down (DepthReply), through the comms layer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agents.server_depth import ServerDepth
from cgsim.comms import DepthRequest, LinkConfig
from cgsim.models.depth import DepthEstimate, get_depth_model
from server.depth_service import DepthService, DepthServiceError
from test_server_fixtures import K_SMALL, Mission


def _depth(aid: int, kid: int) -> np.ndarray:
    """A known true depth per (agent, keyframe): a ramp from 1 m plus the ids."""
    v, u = np.mgrid[0:K_SMALL.height, 0:K_SMALL.width]
    return (1.0 + 0.01 * u + 0.1 * aid + 0.001 * kid).astype(np.float32)


def _image(seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (K_SMALL.height, K_SMALL.width, 3), dtype=np.uint8)


def _served_mission(link=None, model="oracle"):
    w = Mission(link)
    w.server.depth_service = DepthService(get_depth_model(model), ground_truth=_depth)
    return w


def test_the_server_answers_with_its_models_depth_in_millimetres():
    w = _served_mission()
    a = w.add_agent(1)
    w.run(0.3)
    a.request_depth(7, _image())
    w.run(0.5, until=lambda: 7 in a.depth_replies)
    rep = a.take_depth(7)
    assert rep is not None and a.take_depth(7) is None  # taken once
    np.testing.assert_allclose(rep.depth, _depth(1, 7), atol=0.0005 + 1e-6)  # oracle, 1 mm steps
    assert w.server.stats.depth_requests == w.server.stats.depth_replies == 1


def test_server_depth_estimator_waits_through_the_network_and_at_10_percent_loss():
    w = _served_mission(LinkConfig(latency_s=0.02, loss=0.1), model="oracle")
    a = w.add_agent(2)
    w.run(0.5)
    est = ServerDepth(a, pump=lambda: w.run(0.005), fallback=None, timeout_s=5.0)
    for k in range(5):
        est.frame_index = 10 + k
        d = est.estimate(_image(k), K_SMALL.K)
        assert isinstance(d, DepthEstimate)
        np.testing.assert_allclose(d.depth, _depth(2, 10 + k), atol=0.0005 + 1e-6)
    s = est.stats()
    assert s["depth_replies"] == 5 and s["depth_timeouts"] == 0 and s["depth_wait_median_s"] >= 0.04  # 2 x latency


def test_without_a_depth_service_the_agent_falls_back_to_its_own_model():
    w = Mission()  # no depth service: the request is counted as unsupported, never answered
    a = w.add_agent(1)
    w.run(0.3)
    local = get_depth_model("oracle")
    est = ServerDepth(a, pump=lambda: w.run(0.01), fallback=local, timeout_s=0.2)
    gt = _depth(1, 3)
    est.frame_index = 3
    d = est.estimate(_image(), K_SMALL.K, gt_depth=gt)
    np.testing.assert_array_equal(d.depth, gt)
    assert est.timeouts == 1 and est.replies == 0
    assert w.server.guard.counters["unsupported_message"] >= 1
    bare = ServerDepth(a, pump=lambda: w.run(0.01), timeout_s=0.05)  # no fallback: a clear error
    bare.frame_index = 4
    with pytest.raises(TimeoutError, match="no reply for keyframe 4"):
        bare.estimate(_image(), K_SMALL.K)


def test_bad_requests_are_counted_and_the_server_keeps_serving():
    w = _served_mission()
    a = w.add_agent(1)
    w.run(0.3)
    ok, wrong_size = cv2.imencode(".png", np.zeros((10, 10, 3), np.uint8))
    a._queue(DepthRequest(1, wrong_size.tobytes()))                 # not the Init's 64x48
    a._queue(DepthRequest(2, b"\xff\xd8\xff" + b"\x00" * 50))        # JPEG magic, no image
    w.server.depth_service.ground_truth = lambda aid, kid: None if kid == 3 else _depth(aid, kid)
    a.request_depth(3, _image())                                      # no true depth for it
    a.request_depth(4, _image())                                      # a good one after them
    w.run(1.0, until=lambda: 4 in a.depth_replies)
    assert 4 in a.depth_replies and not {1, 2, 3} & set(a.depth_replies)
    assert w.server.guard.counters["depth_request_failed"] == 3


def test_the_service_refuses_a_simulated_model_without_ground_truth():
    with pytest.raises(ValueError, match="needs the true depth"):
        DepthService(get_depth_model("simulated"))
    svc = DepthService(get_depth_model("simulated", seed=0), ground_truth=_depth)
    ok, buf = cv2.imencode(".jpg", _image())
    rep = svc.reply(1, K_SMALL, DepthRequest(5, buf.tobytes()))
    ref = get_depth_model("simulated", seed=0).estimate(_image(), K_SMALL.K, gt_depth=_depth(1, 5)).depth
    np.testing.assert_allclose(rep.depth, np.minimum(ref, 65.535), atol=0.0005 + 1e-6)  # the same model's answer
    with pytest.raises(DepthServiceError, match="does not decode"):
        svc.reply(1, K_SMALL, DepthRequest(6, b"\x89PNG\r\n\x1a\n" + b"\x00" * 20))


def test_a_reply_after_the_timeout_is_dropped_and_counted():
    w = _served_mission(LinkConfig(latency_s=0.1))
    a = w.add_agent(1)
    w.run(0.5)
    local = get_depth_model("oracle")
    est = ServerDepth(a, pump=lambda: w.run(0.01), fallback=local, timeout_s=0.05)  # under one round trip
    est.frame_index = 9
    est.estimate(_image(), K_SMALL.K, gt_depth=_depth(1, 9))
    assert est.timeouts == 1
    w.run(1.0)  # the server's answer still comes
    assert w.server.stats.depth_replies == 1 and a.depth_replies_late == 1 and not a.depth_replies


class _FarModel:
    name, uses_ground_truth = "far", False

    def estimate(self, rgb, K, *, gt_depth=None):
        return DepthEstimate(np.full(rgb.shape[:2], 80.0, np.float32))


def test_far_depth_is_clipped_to_what_the_reply_can_carry():
    ok, buf = cv2.imencode(".jpg", _image())
    rep = DepthService(_FarModel()).reply(1, K_SMALL, DepthRequest(1, buf.tobytes()))
    assert 65.5 < float(rep.depth.max()) <= 65.535
    assert rep.encode()  # a valid message


def test_an_image_declaring_a_huge_size_is_refused_before_decoding():
    png = bytearray(cv2.imencode(".png", np.zeros((K_SMALL.height, K_SMALL.width, 3), np.uint8))[1].tobytes())
    png[16:24] = (30000).to_bytes(4, "big") + (30000).to_bytes(4, "big")  # IHDR width, height
    with pytest.raises(DepthServiceError, match="declares 30000x30000"):
        DepthService(_FarModel()).reply(1, K_SMALL, DepthRequest(1, bytes(png)))


def test_server_options_for_depth_are_checked_with_the_option_named(tmp_path):
    import argparse

    from server.depth_service import DatasetDepth
    from server.service import _depth_service

    def args(**kw):
        base = dict(depth_model=None, depth_seed=0, depth_options=None, depth_path=None, depth_ground_truth=None)
        return argparse.Namespace(**{**base, **kw})

    assert _depth_service(args()) is None
    with pytest.raises(ValueError, match="--depth-model 'magic': unknown"):
        _depth_service(args(depth_model="magic"))
    with pytest.raises(ValueError, match="give --depth-ground-truth ROOT"):
        _depth_service(args(depth_model="simulated"))
    with pytest.raises(ValueError, match="--depth-options: not JSON"):
        _depth_service(args(depth_model="oracle", depth_ground_truth=str(tmp_path), depth_options="{bad"))
    with pytest.raises(ValueError, match="--depth-model simulated: "):
        _depth_service(args(depth_model="simulated", depth_ground_truth=str(tmp_path), depth_options='{"bogus": 1}'))
    with pytest.raises(ValueError, match="not a folder"):
        _depth_service(args(depth_model="oracle", depth_ground_truth=str(tmp_path / "none")))
    svc = _depth_service(args(depth_model="simulated", depth_seed=3, depth_ground_truth=str(tmp_path)))
    assert svc.model.seed == 3 and isinstance(svc.ground_truth, DatasetDepth)
    assert svc.ground_truth(1, 0) is None  # no agent name known yet: no truth, the request is counted


def test_the_answered_depths_reach_the_merge_stage_for_the_overlap_graph():
    from test_server_fixtures import tiny_submap

    got = []
    w = Mission(merge_stage=got.append)
    w.server.depth_service = DepthService(get_depth_model("oracle"), ground_truth=_depth)
    a = w.add_agent(1)
    w.run(0.3)
    for kid in (0, 2):  # keyframes 0 and 2 of the submap below (its ids: 0, 1, 2)
        a.request_depth(kid, _image(kid))
    w.run(0.5, until=lambda: len(a.depth_replies) == 2)
    a.upload_submap(tiny_submap(1, 0, k=3))
    w.run(3.0, until=lambda: bool(got))
    assert len(got) == 1
    est = got[0].estimated_depths
    assert sorted(est) == [0, 2]  # keyframe 1 was never asked for: rendered depth there
    np.testing.assert_allclose(est[2], _depth(1, 2), atol=0.0005 + 1e-6)
