"""EncoderPipeline on real frames: regions, skips with reasons, batched encoding, weights handling."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.errors import WeightsError
from aircode_server.encoder.pipeline import EncoderPipeline
from aircode_server.encoder.regions import (
    keypoints_in_region,
    normalize_positions,
    prepare_regions,
)
from aircode_server.encoder.weights import default_weights_path, save_weights


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory) -> Path:
    """A model with real BatchNorm statistics saved as 'trained' so the pipeline path is the shipped one."""
    torch.manual_seed(0)
    model = AirCode().train()
    with torch.no_grad():
        model({"descriptors": torch.rand(2, 50, 128), "positions": torch.rand(2, 50, 2) * 2 - 1})
    path = tmp_path_factory.mktemp("w") / "aircode_sift.pt"
    save_weights(path, model.eval(), keypoints="sift", model_card={"note": "test"}, trained=True)
    return path


def test_encode_real_frame_with_regions_and_skips(rgb, weights_file):
    # Objects at their own scale only: the sum over image scales has its own test below.
    pipeline = EncoderPipeline(weights_path=weights_file, object_max_keypoints=200, object_scales=[1])
    assert pipeline.trained and pipeline.weights_id.startswith("aircode-sift128-")
    assert pipeline.keypoints_name == "sift" and pipeline.descriptor_dim == 2048
    regions = [
        {"bbox": [0, 0, 320, 240], "label": "left", "track_id": 7},
        {"polygon": [[300, 150], [630, 150], [630, 470], [300, 470]], "label": "right"},
        {"bbox": [100.0, 100.0, 101.5, 101.5]},  # too small for 5 key-points
        {"bbox": [700, 500, 800, 600]},  # outside the 640x480 image
    ]
    frame = pipeline.encode(rgb, regions)
    assert (frame.width, frame.height) == (640, 480)
    assert [o.region_index for o in frame.objects] == [0, 1]
    assert [s.region_index for s in frame.skipped] == [2, 3]
    assert frame.skipped[0].reason.startswith("only ") and "(minimum 5)" in frame.skipped[0].reason
    assert frame.skipped[1].reason == "region lies outside the image"
    left, right = frame.objects
    assert left.label == "left" and left.track_id == 7 and right.label == "right"
    assert left.bbox == [0.0, 0.0, 320.0, 240.0]
    assert 5 <= left.num_keypoints <= 200 and right.num_keypoints == 200  # capped
    for obj in frame.objects:
        assert obj.descriptor.shape == (2048,) and obj.descriptor.dtype == np.float32
        assert abs(np.linalg.norm(obj.descriptor) - 1) < 1e-5

    # Batched encode() equals encoding each object on its own through encode_sets, from the
    # same strongest key-points (the pipeline caps by score).
    features = pipeline.extractor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    for obj, spec in zip(frame.objects, prepare_regions(regions, 480, 640)[:2]):
        inside = keypoints_in_region(features["keypoints"], spec)
        inside = np.sort(inside[np.argsort(-features["scores"][inside], kind="stable")[:200]])
        assert inside.size == obj.num_keypoints
        single = pipeline.encode_sets(
            [(normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside])]
        )
        assert np.abs(single[0] - obj.descriptor).max() < 1e-4

    # Gray input gives the same result as RGB (conversion happens once, the same way).
    gray_frame = pipeline.encode(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), regions[:1])
    assert np.abs(gray_frame.objects[0].descriptor - left.descriptor).max() < 1e-5


def test_whole_frame_default_with_default_caps(rgb, weights_file):
    pipeline = EncoderPipeline(weights_path=weights_file)
    frame = pipeline.encode(rgb)
    assert 100 < frame.num_keypoints <= 2048
    (obj,) = frame.objects
    assert obj.region_index == 0 and obj.bbox == [0.0, 0.0, 640.0, 480.0]
    assert obj.num_keypoints == 512
    assert frame.skipped == []


def test_region_less_frame_is_pooled_over_its_grid_boxes(rgb, weights_file):
    """A frame posted without regions: the normalised sum of its own set's descriptor and its
    grid boxes' (frame_pooling_sets); frame_pooling=() and a whole-image box give the one set."""
    from aircode_server.encoder.regions import FRAME_POOLING_GRIDS, frame_pooling_sets

    # At one image scale, frames and objects: the scales have their own tests below. Objects keep a
    # frame's 512 key-points here, so that a whole-image box is the frame's own set (the cap: its own test).
    pooled = EncoderPipeline(weights_path=weights_file, frame_scales=(1.0,), object_scales=(1.0,), object_max_keypoints=512)
    single = EncoderPipeline(weights_path=weights_file, frame_pooling=(), frame_scales=(1.0,), object_scales=(1.0,))
    assert pooled.frame_pooling == FRAME_POOLING_GRIDS and single.frame_pooling == ()
    features = pooled.extractor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    spec = prepare_regions(None, 480, 640)[0]
    inside = keypoints_in_region(features["keypoints"], spec)
    inside = np.sort(inside[np.argsort(-features["scores"][inside], kind="stable")[:512]])
    frame_set = (normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside])
    parts = frame_pooling_sets(*frame_set, FRAME_POOLING_GRIDS)
    assert len(parts) == 1 + 4 + 9  # a textured 640x480 photo: every box holds >= 5 key-points
    expected = pooled.encode_sets(parts).sum(axis=0)
    expected /= np.linalg.norm(expected)

    (obj,) = pooled.encode(rgb).objects
    assert obj.num_keypoints == 512 and obj.bbox == [0.0, 0.0, 640.0, 480.0]
    assert np.abs(obj.descriptor - expected).max() < 1e-4
    (plain,) = single.encode(rgb).objects
    assert np.abs(plain.descriptor - pooled.encode_sets([frame_set])[0]).max() < 1e-4
    # Regions a client sends are one set each, a whole-image box too.
    (boxed,) = pooled.encode(rgb, [{"bbox": [0, 0, 640, 480]}]).objects
    assert np.abs(boxed.descriptor - plain.descriptor).max() < 1e-5
    cos = float(obj.descriptor @ plain.descriptor)
    assert 0.0 < cos < 0.9999  # the parts move the descriptor
    assert np.abs(pooled.encode_objects([frame_set], [True])[0] - obj.descriptor).max() < 1e-5
    with pytest.raises(ValueError, match="flags"):
        pooled.encode_objects([frame_set], [True, False])


def test_region_less_frame_sums_its_image_scales(rgb, weights_file):
    """By default a region-less frame is also described at its other image scales: key-points
    detected on the resized frame, mapped back, cut as the frame, pooled; the descriptor is the
    normalised sum over the scales. Regions are never rescaled."""
    from aircode_server.encoder.keypoints import extract_at_scale
    from aircode_server.encoder.regions import FRAME_SCALES

    multi = EncoderPipeline(weights_path=weights_file)
    alone = EncoderPipeline(weights_path=weights_file, frame_scales=[1])
    assert multi.frame_scales == FRAME_SCALES == (1.0, 0.71, 0.5, 0.35) and alone.frame_scales == (1.0,)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    spec = prepare_regions(None, 480, 640)[0]
    total = np.zeros(2048)
    for scale in FRAME_SCALES:
        features = extract_at_scale(multi.extractor, gray, scale)
        inside = keypoints_in_region(features["keypoints"], spec)
        inside = np.sort(inside[np.argsort(-features["scores"][inside], kind="stable")[:512]])
        frame_set = (normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside])
        total += alone.encode_objects([frame_set], [True])[0]  # the scale's pooled descriptor
    expected = total / np.linalg.norm(total)

    (obj,) = multi.encode(rgb).objects
    (plain,) = alone.encode(rgb).objects
    assert obj.num_keypoints == plain.num_keypoints == 512  # the frame's own set, as before
    assert np.abs(obj.descriptor - expected).max() < 1e-4
    # The other scales move it (this random-init file's descriptors are all nearly parallel).
    assert np.abs(obj.descriptor - plain.descriptor).max() > 2e-4  # twice the tolerance above
    assert len(multi.frame_scale_sets(gray)) == 3
    # Regions a client sends are described at the object scales, the same with or without frame scales.
    box = [{"bbox": [0, 0, 640, 480]}]
    assert np.abs(multi.encode(rgb, box).objects[0].descriptor - alone.encode(rgb, box).objects[0].descriptor).max() < 1e-6
    frame_set = (np.zeros((6, 2), np.float32), np.full((6, 128), 0.1, np.float32))
    with pytest.raises(ValueError, match="scale_sets has 2 entries"):
        multi.encode_objects([frame_set], [True], [[], []])
    # A blank frame at scale 1 is skipped as before; tiny frames get no extra scale sets.
    assert multi.encode(np.full((64, 64, 3), 90, np.uint8)).objects == []
    assert multi.frame_scale_sets(np.full((12, 12), 90, np.uint8)) == []


def test_regions_sum_their_image_scales(rgb, weights_file):
    """By default an object (a region a client sends) is also described at its other image scales:
    its key-points cut from those detected on the resized frame, mapped back, each scale's set
    encoded on its own (not pooled); the descriptor is the normalised sum over the scales where it
    keeps enough key-points. Its stored encoder names the scales; at scale 1 alone it is the
    bare weights id, as before. (On the extractor's own conf and at 512 key-points here; the served
    key-point conf and cap of objects: the next tests.)"""
    from aircode_server.encoder.keypoints import extract_at_scale
    from aircode_server.encoder.regions import OBJECT_SCALES

    multi = EncoderPipeline(weights_path=weights_file, object_keypoint_conf={}, object_max_keypoints=512, box_ownership=False)
    alone = EncoderPipeline(weights_path=weights_file, object_scales=[1], object_keypoint_conf={}, object_max_keypoints=512,
                            box_ownership=False)
    assert multi.object_scales == OBJECT_SCALES == (1.0, 0.71, 0.5, 0.35) and alone.object_scales == (1.0,)
    assert alone.object_encoder_version == alone.weights_id
    assert multi.object_encoder_version == f"{multi.weights_id}+objects:scales=1,0.71,0.5,0.35"
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    # A box with many key-points, and one that keeps too few below scale 1 (its smaller scales drop out).
    regions = [{"bbox": [100, 80, 420, 400]}, {"bbox": [400, 300, 440, 340]}]
    specs = prepare_regions(regions, 480, 640)
    expected, kept = [], []
    for spec in specs:
        total, used = np.zeros(2048), []
        for scale in OBJECT_SCALES:
            features = extract_at_scale(multi.extractor, gray, scale)
            inside = keypoints_in_region(features["keypoints"], spec)
            inside = np.sort(inside[np.argsort(-features["scores"][inside], kind="stable")[:512]])
            if inside.size < 5:
                continue
            region_set = (normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside])
            total += alone.encode_sets([region_set])[0]  # the scale's own descriptor, not pooled
            used.append(scale)
        expected.append(total / np.linalg.norm(total))
        kept.append(used)
    assert kept[0] == list(OBJECT_SCALES) and kept[1] == [1.0, 0.71]  # too few key-points at 0.5 and 0.35
    got = multi.encode(rgb, regions).objects
    plain = alone.encode(rgb, regions).objects
    assert [o.num_keypoints for o in got] == [o.num_keypoints for o in plain]  # scale 1's count, as before
    for obj, want in zip(got, expected):
        assert np.abs(obj.descriptor - want).max() < 1e-4
    assert np.abs(got[0].descriptor - plain[0].descriptor).max() > 2e-4  # the other scales move it
    # Whole frames are untouched by the object scales.
    assert np.abs(multi.encode(rgb).objects[0].descriptor
                  - EncoderPipeline(weights_path=weights_file, object_scales=[1]).encode(rgb).objects[0].descriptor).max() < 1e-6


def test_regions_are_cut_from_the_objects_key_points_and_bare_frames_from_their_own(rgb, weights_file):
    """A frame posted with regions detects its key-points under object_keypoint_conf (served:
    regions.OBJECT_KEYPOINT_CONF, SIFT's weaker ones too and no cap), at every object scale; a
    frame posted without regions keeps the extractor's conf. The stored encoder names the conf."""
    from aircode_server.config import Settings
    from aircode_server.encoder.keypoints import build_keypoint_extractor
    from aircode_server.encoder.regions import OBJECT_KEYPOINT_CONF

    served = EncoderPipeline(weights_path=weights_file)
    plain = EncoderPipeline(weights_path=weights_file, object_keypoint_conf={})  # both cut objects at 128 key-points
    assert served.object_keypoint_conf == OBJECT_KEYPOINT_CONF["sift"] == {"contrast_threshold": 0.02, "max_keypoints": -1}
    assert served.object_extractor.conf == {**served.extractor.conf, **OBJECT_KEYPOINT_CONF["sift"]}
    assert plain.object_extractor is plain.extractor
    assert served.object_encoder_version == (
        f"{served.weights_id}+objects:scales=1,0.71,0.5,0.35;keypoints=contrast_threshold:0.02,max_keypoints:-1;cap=128;boxes=owned")
    assert served.frame_encoder_version == plain.frame_encoder_version  # frames are described as before
    # The served conf is the plain one with the objects' extractor: the same descriptors.
    twin = EncoderPipeline(weights_path=weights_file, object_keypoint_conf={})
    twin.extractor = twin.object_extractor = build_keypoint_extractor("sift", **OBJECT_KEYPOINT_CONF["sift"])
    regions = [{"bbox": [100, 80, 420, 400]}, {"bbox": [400, 300, 440, 340]}]
    got, want, before = (p.encode(rgb, regions) for p in (served, twin, plain))
    assert got.num_keypoints == want.num_keypoints > before.num_keypoints  # weaker key-points are found too
    assert [o.num_keypoints for o in got.objects] == [o.num_keypoints for o in want.objects]
    for a, b in zip(got.objects, want.objects):
        assert np.abs(a.descriptor - b.descriptor).max() < 1e-5
    # Bare frames: the extractor's conf, whatever the objects'.
    assert np.abs(served.encode(rgb).objects[0].descriptor - plain.encode(rgb).objects[0].descriptor).max() < 1e-6
    # Refused: an unknown key names the setting; the environment sets the conf as JSON.
    with pytest.raises(ValueError, match="AIRCODE_OBJECT_KEYPOINT_CONF.*unknown sift conf keys"):
        EncoderPipeline(weights_path=weights_file, object_keypoint_conf={"contrast": 0.02})
    assert Settings(_env_file=None).object_keypoint_conf is None
    import os

    os.environ["AIRCODE_OBJECT_KEYPOINT_CONF"] = "{}"
    try:
        assert Settings(_env_file=None).object_keypoint_conf == {}
    finally:
        del os.environ["AIRCODE_OBJECT_KEYPOINT_CONF"]


def test_regions_keep_their_strongest_key_points_as_the_weights_were_trained(rgb, weights_file, monkeypatch, tmp_path):
    """An object (a region a client sends) keeps its OBJECT_MAX_KEYPOINTS (128) strongest key-points at
    every object scale, as many as the weights were trained with; a frame posted without regions keeps
    max_keypoints_per_object (512). The stored encoder names a cap other than 512."""
    from aircode_server.config import Settings
    from aircode_server.encoder.regions import (
        MAX_KEYPOINTS_PER_OBJECT,
        OBJECT_MAX_KEYPOINTS,
    )
    from pydantic import ValidationError

    served = EncoderPipeline(weights_path=weights_file)
    wide = EncoderPipeline(weights_path=weights_file, object_max_keypoints=MAX_KEYPOINTS_PER_OBJECT)
    assert served.object_max_keypoints == OBJECT_MAX_KEYPOINTS == 128 and served.max_keypoints_per_object == 512
    assert served.object_encoder_version == wide.object_encoder_version.replace(";boxes=owned", ";cap=128;boxes=owned")
    regions = [{"bbox": [0, 0, 640, 480]}, {"bbox": [400, 300, 440, 340]}]  # the whole image; a small box
    got, before = served.encode(rgb, regions), wide.encode(rgb, regions)
    assert before.objects[0].num_keypoints > 128 == got.objects[0].num_keypoints
    assert got.objects[1].num_keypoints == before.objects[1].num_keypoints < 128  # a small box keeps all it has
    assert np.abs(got.objects[1].descriptor - before.objects[1].descriptor).max() < 1e-5
    assert np.abs(got.objects[0].descriptor - before.objects[0].descriptor).max() > 1e-3
    # Each scale's set is cut at the cap too: the same as encoding the 128 strongest at every scale.
    for sets in served.object_scale_sets(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), prepare_regions(regions, 480, 640)[:1]):
        assert all(1 <= len(positions) <= 128 for positions, _ in sets)
    # A frame without regions keeps its 512, whatever the objects' cap.
    frame = served.encode(rgb)
    assert frame.objects[0].num_keypoints == 512
    assert np.abs(frame.objects[0].descriptor - wide.encode(rgb).objects[0].descriptor).max() < 1e-6
    with pytest.raises(ValueError, match=r"object_max_keypoints \(4\) must be >= min_keypoints"):
        EncoderPipeline(weights_path=weights_file, object_max_keypoints=4)
    monkeypatch.setenv("AIRCODE_OBJECT_MAX_KEYPOINTS", "256")
    assert Settings(data_dir=tmp_path).object_max_keypoints == 256
    monkeypatch.setenv("AIRCODE_OBJECT_MAX_KEYPOINTS", "3")
    with pytest.raises(ValidationError, match="object_max_keypoints"):
        Settings(data_dir=tmp_path)


@pytest.mark.parametrize("what", ["frame", "object"])
@pytest.mark.parametrize("scales, message", [([0.5, 1.0], "first must be 1"), ([1.0, 1.2], "distinct values in"),
                                             ([1.0, 0.5, 0.5], "distinct values in"), ([1.0, 0.0], "distinct values in")])
def test_bad_image_scales_are_refused(weights_file, scales, message, monkeypatch, tmp_path, what):
    import json

    from aircode_server.config import Settings
    from pydantic import ValidationError

    with pytest.raises(ValueError, match=f"{what} scales .*{message}"):
        EncoderPipeline(weights_path=weights_file, **{f"{what}_scales": scales})
    monkeypatch.setenv(f"AIRCODE_{what.upper()}_SCALES", json.dumps(scales))
    with pytest.raises(ValidationError, match=f"{what}_scales"):
        Settings(data_dir=tmp_path)


def test_frame_scales_setting_takes_tilts(tmp_path, monkeypatch):
    """AIRCODE_FRAME_SCALES: a pair [sx, sy] is a tilt (the frame resized by sx across, sy down); [s, s] is s;
    a tilt outside (0, 1] is refused by name. Regions' scales take numbers only."""
    from aircode_server.config import Settings
    from pydantic import ValidationError

    monkeypatch.setenv("AIRCODE_FRAME_SCALES", "[1, 0.71, [0.5, 1], [1, 0.5], [0.35, 0.35]]")
    settings = Settings(data_dir=tmp_path)
    assert settings.frame_scales == [1.0, 0.71, (0.5, 1.0), (1.0, 0.5), 0.35]
    pipeline = EncoderPipeline(allow_untrained=True, frame_scales=settings.frame_scales)
    assert pipeline.frame_scales == (1.0, 0.71, (0.5, 1.0), (1.0, 0.5), 0.35)
    assert "frames:scales=1,0.71,0.5x1,1x0.5,0.35;" in pipeline.frame_encoder_version
    for bad in ("[1, [0.5, 1.5]]", "[1, [0.5, 1], [0.5, 1]]", "[1, [1, 1]]"):
        monkeypatch.setenv("AIRCODE_FRAME_SCALES", bad)
        with pytest.raises(ValidationError, match="tilts"):
            Settings(data_dir=tmp_path)
    monkeypatch.setenv("AIRCODE_FRAME_SCALES", "[1]")
    monkeypatch.setenv("AIRCODE_OBJECT_SCALES", "[1, [0.5, 1]]")
    with pytest.raises(ValidationError, match="object_scales"):
        Settings(data_dir=tmp_path)


@pytest.mark.parametrize("setting, grids", [(None, "default"), ("false", ())])
def test_service_setting_turns_frame_pooling_off(tmp_path, weights_file, monkeypatch, setting, grids):
    from aircode_server.config import Settings
    from aircode_server.encoder.regions import FRAME_POOLING_GRIDS, FRAME_SCALES
    from aircode_server.service import AirCodeService

    if setting is not None:
        monkeypatch.setenv("AIRCODE_FRAME_POOLING", setting)
        monkeypatch.setenv("AIRCODE_FRAME_SCALES", "[1, 0.6]")
    try:
        svc = AirCodeService.open(Settings(data_dir=tmp_path / "data", weights_path=weights_file))
        try:
            assert svc.pipeline.frame_pooling == (FRAME_POOLING_GRIDS if grids == "default" else grids)
            assert svc.pipeline.frame_scales == (FRAME_SCALES if setting is None else (1.0, 0.6))
        finally:
            svc.close()
    finally:
        torch.set_flush_denormal(False)  # open() sets it for the server process; later tests (hypothesis) need subnormals


@pytest.mark.parametrize("grids", [[(0, 0.5)], [(2, 0.0)], [(2, 1.5)], [(1.5, 0.5)]])
def test_bad_frame_pooling_grids_are_refused(weights_file, grids):
    with pytest.raises(ValueError, match="frame pooling grid"):
        EncoderPipeline(weights_path=weights_file, frame_pooling=grids)


def test_blank_frame_is_skipped_with_reason(weights_file):
    frame = EncoderPipeline(weights_path=weights_file).encode(np.full((64, 64, 3), 90, np.uint8))
    assert frame.objects == []
    assert frame.skipped[0].reason == "only 0 key-points inside the region (minimum 5)"


@pytest.mark.parametrize(
    "image, error, message",
    [
        (np.zeros((20, 20, 2), np.uint8), ValueError, r"shape \(20, 20, 2\)"),
        (np.zeros((20, 20, 3), np.float32), ValueError, "dtype float32, expected uint8"),
        ([[0, 1], [2, 3]], TypeError, "numpy array"),
    ],
)
def test_bad_images(weights_file, image, error, message):
    with pytest.raises(error, match=message):
        EncoderPipeline(weights_path=weights_file).encode(image)


def test_encode_sets_checks_shapes(weights_file):
    pipeline = EncoderPipeline(weights_path=weights_file)
    with pytest.raises(ValueError, match=r"set 0: descriptors have shape \(6, 64\), expected \(6, 128\)"):
        pipeline.encode_sets([(np.zeros((6, 2)), np.zeros((6, 64)))])
    with pytest.raises(ValueError, match="no key-points"):
        pipeline.encode_sets([(np.zeros((0, 2)), np.zeros((0, 128)))])
    assert pipeline.encode_sets([]).shape == (0, 2048)


def test_missing_weights_are_never_silently_untrained(tmp_path):
    if default_weights_path("sift").is_file():
        pipeline = EncoderPipeline()  # the shipped file
        assert pipeline.weights_path == default_weights_path("sift")
        assert pipeline.trained == (not pipeline.weights_id.endswith("-untrained"))
    else:
        with pytest.raises(WeightsError, match="no trained weights are shipped for key-points 'sift'"):
            EncoderPipeline()
    with pytest.raises(WeightsError, match="does not exist"):
        EncoderPipeline(weights_path=tmp_path / "nope.pt", allow_untrained=True)


def test_untrained_is_labelled_and_reproducible(monkeypatch, tmp_path):
    # Point the default path somewhere empty so the test does not depend on shipped weights.
    monkeypatch.setattr(
        "aircode_server.encoder.pipeline.default_weights_path", lambda keypoints="sift": tmp_path / "none.pt"
    )
    a = EncoderPipeline(allow_untrained=True)
    b = EncoderPipeline(allow_untrained=True)
    assert a.trained is False and a.weights_id.endswith("-untrained")
    assert a.weights_id == b.weights_id
    with pytest.raises(WeightsError):
        EncoderPipeline()


def test_mismatched_weights_refused_by_pipeline(tmp_path):
    path = tmp_path / "sp.pt"
    save_weights(path, AirCode(descriptor_dim=256, head_dim=16, output_dim=32), keypoints="superpoint", trained=True)
    with pytest.raises(WeightsError, match="made for key-points 'superpoint'"):
        EncoderPipeline(weights_path=path)


def test_superpoint_backend_end_to_end(tmp_path, rgb):
    from aircode_server.encoder.superpoint import SuperPoint

    torch.manual_seed(0)
    superpoint_path = tmp_path / "superpoint_v1.pth"
    torch.save(SuperPoint().state_dict(), superpoint_path)
    weights = tmp_path / "aircode_superpoint.pt"
    save_weights(weights, AirCode(descriptor_dim=256, head_dim=32), keypoints="superpoint", trained=True)
    pipeline = EncoderPipeline(
        keypoints="superpoint", weights_path=weights, superpoint_weights=superpoint_path,
        keypoint_conf={"max_keypoints": 500},
    )
    assert pipeline.keypoints_name == "superpoint" and pipeline.extractor.descriptor_dim == 256
    frame = pipeline.encode(rgb, [{"bbox": [0, 0, 320, 240]}, {"bbox": [320, 240, 640, 480]}])
    assert 0 < frame.num_keypoints <= 500
    assert [o.region_index for o in frame.objects] == [0, 1]
    assert all(o.descriptor.shape == (2048,) for o in frame.objects)
    # SuperPoint weights for the wrong backend are refused before any frame is encoded.
    with pytest.raises(WeightsError, match="made for key-points 'superpoint'"):
        EncoderPipeline(keypoints="sift", weights_path=weights)
    with pytest.raises(WeightsError, match="weights_path"):
        EncoderPipeline(keypoints="superpoint", weights_path=weights)


def test_the_default_min_score_is_the_cards_only_at_the_cap_it_validated(tmp_path, caplog):
    """The card's thresholds were validated on objects cut at its training view's cap (128); the
    server cuts objects there by default, so its default min_score is the card's threshold for its
    object encoding. Served at another cap (AIRCODE_OBJECT_MAX_KEYPOINTS), no threshold of the card
    was chosen for its objects: it falls back to the card's plain one and says so at start."""
    from aircode_server.app import create_app
    from aircode_server.config import Settings
    from aircode_server.encoder.regions import (
        OBJECT_KEYPOINT_CONF,
        OBJECT_SCALES,
        object_encoding_key,
    )
    from aircode_server.service import AirCodeService
    from fastapi.testclient import TestClient

    try:
        served = AirCodeService.open(Settings(data_dir=tmp_path / "served"))
        wide = AirCodeService.open(Settings(data_dir=tmp_path / "wide", object_max_keypoints=512))
        try:
            card = served.model_card
            key = object_encoding_key(OBJECT_SCALES, OBJECT_KEYPOINT_CONF["sift"])
            assert served.object_validation_cap == wide.object_validation_cap == served.pipeline.object_max_keypoints == 128
            assert served.object_cap_validated and not wide.object_cap_validated
            assert served.default_min_score == pytest.approx(card["object_scales"]["thresholds"][key])
            assert wide.object_scales_threshold is None and wide.default_min_score == pytest.approx(card["threshold"])
        finally:
            served.close()
            wide.close()
        for name, cap, warned in (("quiet", 128, False), ("loud", 512, True)):
            caplog.clear()
            app = create_app(Settings(data_dir=tmp_path / name, object_max_keypoints=cap))
            with caplog.at_level("WARNING", logger="aircode_server"), TestClient(app) as client:
                assert client.get("/healthz").json()["object_encoder"].endswith(";cap=128;boxes=owned") == (cap == 128)
            said = "objects are cut at 512 key-points (AIRCODE_OBJECT_MAX_KEYPOINTS), but the weights' model card validated"
            assert (said in caplog.text) == warned
    finally:
        torch.set_flush_denormal(False)


def test_boxes_posted_together_share_out_their_overlap(rgb, weights_file, monkeypatch, tmp_path):
    """Two partly overlapping boxes of one frame (people side by side) each keep the key-points of the
    overlap that lie deeper in them, at every object scale; a box overlapping no other, a box nested
    in another and a mask region are described as alone. The stored encoder says so."""
    from aircode_server.config import Settings
    from aircode_server.encoder.regions import (
        BOX_KEYPOINT_OWNERSHIP,
        box_neighbours,
        owned_keypoints,
    )

    # No cap on key-points per object, so that the counts show what each box keeps.
    owning = EncoderPipeline(weights_path=weights_file, object_max_keypoints=10**5)
    alone = EncoderPipeline(weights_path=weights_file, object_max_keypoints=10**5, box_ownership=False)
    assert owning.box_ownership is BOX_KEYPOINT_OWNERSHIP is True and alone.box_ownership is False
    assert owning.object_encoder_version == alone.object_encoder_version + ";boxes=owned"
    assert EncoderPipeline(weights_path=weights_file).object_encoder_version.endswith(";cap=128;boxes=owned")
    left, right, lone, inner = [60, 60, 300, 400], [150, 60, 390, 400], [480, 300, 620, 470], [220, 150, 280, 250]
    mask = np.zeros((480, 640), bool)
    mask[100:380, 250:400] = True  # overlaps both boxes, and keeps all its key-points
    regions = [{"bbox": left}, {"bbox": right}, {"bbox": lone}, {"bbox": inner}, {"mask": mask}]
    got, before = owning.encode(rgb, regions), alone.encode(rgb, regions)
    assert [o.region_index for o in got.objects] == [o.region_index for o in before.objects] == [0, 1, 2, 3, 4]
    for k in (0, 1):  # the overlapping pair: each gives the other part of the overlap
        assert got.objects[k].num_keypoints < before.objects[k].num_keypoints
        # (this file's untrained-like descriptors move little; the same key-points would give < 1e-5)
        assert np.abs(got.objects[k].descriptor - before.objects[k].descriptor).max() > 1e-4
    for k in (2, 3, 4):  # alone, nested in left and right, a mask
        assert got.objects[k].num_keypoints == before.objects[k].num_keypoints
        assert np.abs(got.objects[k].descriptor - before.objects[k].descriptor).max() < 1e-5
    # The scale-1 set is exactly the owned key-points ...
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    specs = prepare_regions(regions, 480, 640)
    near = box_neighbours(specs)
    assert near[0] == [[150.0, 60.0, 390.0, 400.0], [480.0, 300.0, 620.0, 470.0], [220.0, 150.0, 280.0, 250.0]]
    assert near[4] == []
    features = owning.object_extractor(gray)
    inside = keypoints_in_region(features["keypoints"], specs[0])
    owned = owned_keypoints(features["keypoints"], inside, specs[0].bbox, near[0])
    assert got.objects[0].num_keypoints == owned.size < inside.size == before.objects[0].num_keypoints
    # ... and every other scale's set shares out the overlap too.
    for shared_sets, whole_sets in zip(owning.object_scale_sets(gray, specs[:2], near[:2]),
                                       owning.object_scale_sets(gray, specs[:2])):
        assert len(shared_sets) == len(whole_sets) == 3
        assert all(len(a) <= len(b) for (a, _), (b, _) in zip(shared_sets, whole_sets))
        assert sum(len(a) for a, _ in shared_sets) < sum(len(b) for b, _ in whole_sets)
    monkeypatch.setenv("AIRCODE_BOX_KEYPOINT_OWNERSHIP", "false")
    assert Settings(data_dir=tmp_path).box_keypoint_ownership is False
