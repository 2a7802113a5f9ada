"""The keyframe-encoder Protocol, registry, wire form and the default ``vlad`` encoder."""

import numpy as np
import pytest

from cgsim.models.encoder import (
    EncoderArtifactError,
    KeyframeEncoder,
    encoder_names,
    encoding_from_bytes,
    encoding_to_bytes,
    get_encoder,
)
from cgsim.models.encoder_vlad import ARTIFACT_KEYS, DEFAULT_ARTIFACT, VladEncoder, dense_rootsift, vlad_aggregate


def _scene_image(seed, h=120, w=160):
    """A synthetic 'room': coloured smooth blobs and a few hard-edged rectangles."""
    import cv2

    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 255, (h // 8, w // 8, 3)).astype(np.float32)
    img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(12):
        x0, y0 = rng.integers(0, w - 10), rng.integers(0, h - 10)
        x1, y1 = x0 + rng.integers(5, 50), y0 + rng.integers(5, 40)
        img[y0:y1, x0:x1] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _moved(img, dx=6, dy=3, gain=1.05):
    """The same view from a slightly moved camera: a small shift (border replicated) and gain."""
    import cv2

    M = np.float32([[1, 0, dx], [0, 1, dy]])
    out = cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out.astype(np.float32) * gain, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def enc():
    return get_encoder("vlad")


def test_registry():
    assert {"vlad", "netvlad"} <= set(encoder_names())
    with pytest.raises(KeyError, match="known: .*vlad"):
        get_encoder("dinov3")


def test_vlad_shape_norm_determinism(enc):
    assert isinstance(enc, KeyframeEncoder)
    assert enc.name == "vlad" and 64 <= enc.dim <= 1024     # <= 2 KB as float16
    img = _scene_image(0)
    v = enc.encode(img)
    assert v.shape == (enc.dim,) and v.dtype == np.float32
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(v, enc.encode(img.copy()))
    assert np.array_equal(v, VladEncoder().encode(img))     # a second instance agrees


def test_vlad_accepts_other_resolutions(enc):
    import cv2

    img = _scene_image(1)
    big = cv2.resize(img, (320, 240), interpolation=cv2.INTER_CUBIC)
    assert enc.encode(big).shape == (enc.dim,)
    assert float(enc.encode(big) @ enc.encode(img)) > 0.8


def test_vlad_rejects_bad_images(enc):
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(np.zeros((120, 160, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        enc.encode(np.zeros((120, 160), np.uint8))


def test_vlad_flat_image_is_finite(enc):
    v = enc.encode(np.full((120, 160, 3), 128, np.uint8))
    assert np.all(np.isfinite(v))


def test_same_place_moved_scores_higher_than_another_place(enc):
    for seed in range(3):
        a = _scene_image(10 + seed)
        same = float(enc.encode(a) @ enc.encode(_moved(a)))
        other = float(enc.encode(a) @ enc.encode(_scene_image(100 + seed)))
        assert same > other + 0.05, (seed, same, other)


def test_wire_form_roundtrip(enc):
    v = enc.encode(_scene_image(2))
    b = encoding_to_bytes(v)
    assert len(b) == 2 * enc.dim and len(b) <= 2048
    w = encoding_from_bytes(b, enc.dim)
    assert float(v @ w) > 0.9999
    with pytest.raises(ValueError, match="expected"):
        encoding_from_bytes(b, enc.dim + 1)


def test_dense_rootsift_and_vlad_blocks():
    img = _scene_image(3)
    d = dense_rootsift(img[..., 1], step=4, bin_sizes=(2, 4))
    assert d.ndim == 2 and d.shape[1] == 128 and len(d) > 100
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)   # RootSIFT is unit L2
    assert dense_rootsift(np.zeros((40, 40), np.uint8), 4, (2,)).shape == (0, 128)
    c = np.eye(4, 128, dtype=np.float32)
    v = vlad_aggregate(d, c)
    assert v.shape == (512,) and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)


# ---------------------------------------------------------------- artifact loading errors

def _artifact():
    with np.load(DEFAULT_ARTIFACT) as z:
        return {k: z[k] for k in z.files}


def test_shipped_artifact_is_small_and_complete():
    # version 3 carries a full-rank int8 learned whitening (976 x 976): ~0.9 MiB compressed
    assert DEFAULT_ARTIFACT.stat().st_size <= 1200 * 1024
    art = _artifact()
    assert set(ARTIFACT_KEYS) <= set(art)
    assert int(art["version"]) == 3 and art["post_proj"].shape[0] > 0


def test_version2_artifact_still_reads_without_whitening(tmp_path, enc):
    art = _artifact()
    for key in ("post_mean", "post_proj", "post_scale"):
        art.pop(key, None)
    art["version"] = np.int64(2)
    p = tmp_path / "v2.npz"
    np.savez(p, **art)
    old = VladEncoder(p)
    assert old.version == 2 and old.dim == old.pre_dim == enc.pre_dim
    img = _scene_image(5)
    np.testing.assert_array_equal(old.encode(img), enc.pre_encode(img))


def test_learned_whitening_stage_applies_the_projection(tmp_path, enc):
    """encode = L2(post_proj * post_scale @ (pre_encode - post_mean)), on an artifact with a known P."""
    art = _artifact()
    d0 = art["post_mean"].shape[0]
    rng = np.random.default_rng(0)
    q = rng.integers(-127, 128, (16, d0)).astype(np.int8)
    art.update(post_proj=q, post_scale=np.full(16, 0.01, np.float32), post_mean=np.full(d0, 0.001, np.float32))
    p = tmp_path / "p16.npz"
    np.savez(p, **art)
    e = VladEncoder(p)
    assert e.dim == 16
    img = _scene_image(6)
    y = (q.astype(np.float32) * 0.01) @ (enc.pre_encode(img) - 0.001)
    np.testing.assert_allclose(e.encode(img), y / np.linalg.norm(y), atol=1e-5)
    art["post_scale"] = art["post_scale"][:-1]
    np.savez(tmp_path / "bad_post.npz", **art)
    with pytest.raises(EncoderArtifactError, match="bad_post.npz"):
        VladEncoder(tmp_path / "bad_post.npz")


def test_fit_learned_whitening_known_answer():
    """Synthetic places: a nuisance direction varies a lot between views of one place, a
    signal direction separates places. Learned whitening (shrink 0) makes the covariance of
    matching differences the identity, keeps the rotation orthonormal, and ranks matching
    pairs above non-matching ones where raw cosine does not."""
    from cgsim.models.place_recognition import precision_at_recall
    from cgsim.models.train_codebook import fit_learned_whitening

    rng = np.random.default_rng(1)
    D, places, views = 8, 40, 4
    signal = np.array([1, 0, 0, 1, 1, 1, 1, 1], float)     # places differ along 6 directions
    centre = rng.normal(0, 1, (places, D)) * signal[None] + np.array([0, 0, 3, 0, 0, 0, 0, 0])
    X = np.repeat(centre, views, 0) + rng.normal(0, 0.1, (places * views, D))
    X[:, 1] += rng.normal(0, 3.0, places * views)          # nuisance: large, within a place
    label = np.repeat(np.arange(places), views)
    pairs = np.array([(i, j) for i in range(len(X)) for j in range(i + 1, len(X))])
    cov = (label[pairs[:, 0]] == label[pairs[:, 1]]).astype(float)
    mu, P, info = fit_learned_whitening([X], [pairs], [cov], shrink=0.0)
    assert P.shape == (D, D) and info["lw_matching_pairs"] == places * views * (views - 1) // 2
    dp = X[pairs[cov > 0, 0]] - X[pairs[cov > 0, 1]]
    Cs = dp.T @ dp / len(dp)
    np.testing.assert_allclose(P @ Cs @ P.T, np.eye(D), atol=1e-6)
    def l2(a):
        return a / np.linalg.norm(a, axis=1, keepdims=True)
    def score(Z):
        Z = l2(Z)
        return np.sum(Z[pairs[:, 0]] * Z[pairs[:, 1]], 1)
    raw, _ = precision_at_recall(score(X), cov > 0, 0.6)
    lw, _ = precision_at_recall(score((X - mu) @ P.T), cov > 0, 0.6)
    assert raw < 0.5 and lw > 0.95, (raw, lw)


def test_missing_artifact_names_the_file(tmp_path):
    p = tmp_path / "nowhere.npz"
    with pytest.raises(EncoderArtifactError, match="nowhere.npz.*train_codebook"):
        get_encoder("vlad", path=p)


def test_corrupt_artifact_names_the_file(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"PK\x03\x04 this is not a zip")
    with pytest.raises(EncoderArtifactError, match="junk.npz"):
        VladEncoder(p)


@pytest.mark.parametrize("change", ["drop", "shape", "nan", "version"])
def test_inconsistent_artifact_is_rejected(tmp_path, change):
    art = _artifact()
    if change == "drop":
        del art["centers"]
    elif change == "shape":
        art["centers"] = art["centers"][:, :5]
    elif change == "nan":
        art["pca_mean"] = art["pca_mean"].copy()
        art["pca_mean"][0] = np.nan
    else:
        art["version"] = np.int64(99)
    p = tmp_path / f"{change}.npz"
    np.savez(p, **art)
    with pytest.raises(EncoderArtifactError, match=f"{change}.npz"):
        VladEncoder(p)


# ---------------------------------------------------------------- on renders of the simulator

@pytest.mark.slow
def test_renders_moved_camera_beats_other_room(enc):
    sim = pytest.importorskip("cgsim.sim.scenes")
    from cgsim.sim.renderer import SceneRenderer
    from cgsim.types import CameraIntrinsics

    K = CameraIntrinsics.from_fov(160, 120, 60.0)
    scene = sim.load_scene("apartment")
    rooms = scene.navmap().rooms
    h = 1.4
    (x0, y0), (x1, y1) = rooms["living"], rooms["bedroom"]
    with SceneRenderer(scene.build_model(1, K), K, depth=False) as r:
        a = r.render(0, sim.cam_pose_looking((x0, y0, h), (x0 - 2, y0, h)))[0]
        moved = r.render(0, sim.cam_pose_looking((x0 + 0.2, y0 + 0.1, h), (x0 - 2, y0 + 0.2, h)))[0]
        other = r.render(0, sim.cam_pose_looking((x1, y1, h), (x1 + 2, y1, h)))[0]
    va = enc.encode(a)
    assert float(va @ enc.encode(moved)) > float(va @ enc.encode(other))


def test_color_layout_block_and_artifact_without_pca(tmp_path):
    from cgsim.models.encoder_vlad import color_layout

    img = _scene_image(4)
    h = color_layout(img, (2, 2), (4, 4))
    assert h.shape == (4 * (16 + 4),) and np.linalg.norm(h) == pytest.approx(1.0, abs=1e-5)
    assert np.all(h >= 0)
    art = _artifact()
    art["hist_mean"] = art["hist_mean"][:-1]          # inconsistent with hist_grid / hist_bins
    p = tmp_path / "hist.npz"
    np.savez(p, **art)
    with pytest.raises(EncoderArtifactError, match="hist.npz"):
        VladEncoder(p)


@pytest.mark.slow
def test_covisibility_sequence_labels_cross_agent_pairs():
    """The labelled sequences the learned whitening is trained on (and the benchmark uses)."""
    pytest.importorskip("cgsim.sim.scenes")
    from cgsim.models.place_recognition import covisibility_symmetric
    from cgsim.models.train_codebook import render_covisibility_sequence

    rgb, depth, T, agent, K, pairs, cov = render_covisibility_sequence("apartment-1", duration=2.0, width=160, height=120)
    n = len(rgb)
    assert rgb.shape == (n, 120, 160, 3) and depth.shape == (n, 120, 160) and T.shape == (n, 4, 4)
    assert n == 3 * 2 and sorted(set(agent.tolist())) == [0, 1, 2]
    assert len(pairs) == 12 and np.all(pairs[:, 0] < pairs[:, 1]) and np.all(agent[pairs[:, 0]] != agent[pairs[:, 1]])
    assert np.all((cov >= 0) & (cov <= 1))
    i, j = pairs[-1]
    assert cov[-1] == pytest.approx(covisibility_symmetric(T[i], depth[i], T[j], depth[j], K, stride=4))
