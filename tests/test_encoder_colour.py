"""An object's colour fused into its descriptor (AIRCODE_OBJECT_COLOUR): the histogram on hand-made
images, the fusion's scores, the pipeline and a real server with it on, and the eval's option."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from aircode_server.encoder.colour import (
    COLOUR_BINS,
    COLOUR_DIM,
    COLOUR_THRESHOLD,
    check_colour_weight,
    colour_descriptor,
    colour_threshold,
    flat_colour,
    fuse_colour,
    grey_world_gains,
    region_pixels,
)
from conftest import ops_server_env
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"


def bin_of(r: float, g: float) -> int:
    return min(int(r * COLOUR_BINS), COLOUR_BINS - 1) * COLOUR_BINS + min(int(g * COLOUR_BINS), COLOUR_BINS - 1)


def test_histogram_of_hand_made_regions():
    rgb = np.zeros((10, 20, 3), np.uint8)
    rgb[:, :10] = (200, 0, 0)  # red: r = 1, g = 0
    rgb[:, 10:] = (0, 90, 90)  # teal: r = 0, g = 0.5
    everything = np.ones((10, 20), bool)
    c = colour_descriptor(rgb, everything)
    assert c.shape == (COLOUR_DIM,) and c.dtype == np.float32
    expected = np.zeros(COLOUR_DIM, np.float32)
    expected[[bin_of(1.0, 0.0), bin_of(0.0, 0.5)]] = math.sqrt(0.5)  # half the pixels each, square-rooted
    np.testing.assert_allclose(c, expected, atol=1e-6)
    assert np.linalg.norm(c) == pytest.approx(1.0)
    # A region holds only its own pixels; chromaticity ignores intensity (a shadow changes nothing).
    left = region_pixels([-0.5, -0.5, 9.5, 9.5], None, 10, 20)
    picked = np.zeros((10, 20), bool)
    picked[left] = True
    assert picked.sum() == 100 and picked[:, :10].all()
    assert region_pixels([2.4, 1.6, 7.5, 30], None, 10, 20) == (slice(2, 10), slice(2, 8))  # centres inside, clipped
    shaded = rgb.copy()
    shaded[:, :5] = (100, 0, 0)
    np.testing.assert_allclose(colour_descriptor(shaded, left), np.eye(COLOUR_DIM)[bin_of(1.0, 0.0)], atol=1e-6)
    # Too dark (R + G + B < 60) or gray: nothing to tell, the flat histogram.
    dark = np.full((10, 20, 3), 15, np.uint8)
    np.testing.assert_array_equal(colour_descriptor(dark, everything), flat_colour())
    np.testing.assert_array_equal(colour_descriptor(np.zeros((10, 20), np.uint8), everything), flat_colour())
    # A mask region takes its mask's pixels, whatever its box.
    mask = np.zeros((10, 20), bool)
    mask[2:4, 12:15] = True
    np.testing.assert_array_equal(region_pixels([0, 0, 20, 10], mask, 10, 20), mask)
    np.testing.assert_allclose(colour_descriptor(rgb, mask), np.eye(COLOUR_DIM)[bin_of(0.0, 0.5)], atol=1e-6)


def test_grey_world_undoes_a_white_balance():
    """Grey-world gains make the frame's mean gray; a camera's channel gains then cancel, so an
    object's balanced colour is the same under another white balance (up to rounding to uint8)."""
    rng = np.random.default_rng(0)
    rgb = rng.integers(40, 200, size=(60, 80, 3)).astype(np.uint8)
    rgb[..., 2] //= 2  # a bluish-poor frame
    gains = grey_world_gains(rgb)
    means = rgb.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(means * gains, means.mean(), rtol=1e-5)
    assert grey_world_gains(np.zeros((60, 80), np.uint8)) is None
    inside = region_pixels([10, 10, 50, 40], None, 60, 80)
    shifted = np.clip(rgb * np.array([1.2, 1.0, 0.8]), 0, 255).astype(np.uint8)
    plain, moved = colour_descriptor(rgb, inside), colour_descriptor(shifted, inside)
    balanced = colour_descriptor(rgb, inside, gains)
    rebalanced = colour_descriptor(shifted, inside, grey_world_gains(shifted))
    assert float(plain @ moved) < 0.96 and float(balanced @ rebalanced) > 0.9995


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.99))
def test_fused_rows_score_as_the_weighted_sum(seed, weight):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 2048)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    c = np.abs(rng.normal(size=(3, COLOUR_DIM))).astype(np.float32)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    fused = fuse_colour(a, c, weight)
    assert fused.shape == a.shape
    np.testing.assert_allclose(np.linalg.norm(fused, axis=1), 1.0, atol=1e-5)
    head = a[:, : 2048 - COLOUR_DIM] / np.linalg.norm(a[:, : 2048 - COLOUR_DIM], axis=1, keepdims=True)
    if weight == 0.0:
        np.testing.assert_array_equal(fused, a)
    else:
        np.testing.assert_allclose(fused @ fused.T, (1 - weight) * head @ head.T + weight * c @ c.T, atol=1e-5)


def test_bad_colour_weights_are_refused():
    for bad in (1.0, -0.1, float("nan"), "x", None):
        with pytest.raises(ValueError, match="colour weight"):
            check_colour_weight(bad)
    with pytest.raises(ValueError, match="colours have shape"):
        fuse_colour(np.ones((2, 2048), np.float32), np.ones((1, COLOUR_DIM), np.float32), 0.3)
    assert colour_threshold(0.2, 0.0) == pytest.approx(0.2)
    assert colour_threshold(0.2, 0.25) == pytest.approx(0.75 * 0.2 + 0.25 * COLOUR_THRESHOLD)


def test_pipeline_fuses_each_regions_colour_and_names_it(rgb):
    """With a colour weight each region's descriptor is its AirCode descriptor fused with its own
    pixels' colour; a region-less frame is described as without it; the encoder version says so."""
    import torch
    from aircode_server.encoder.pipeline import EncoderPipeline

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        plain, coloured = EncoderPipeline(), EncoderPipeline(object_colour=0.3)
        assert coloured.object_encoder_version == plain.object_encoder_version + ";colour=0.3"
        assert coloured.frame_encoder_version == plain.frame_encoder_version
        mask = np.zeros(rgb.shape[:2], bool)
        mask[100:380, 250:400] = True
        regions = [{"bbox": [60, 60, 300, 400]}, {"bbox": [1, 2, 639, 479]}, {"mask": mask}]
        got, base = coloured.encode(rgb, regions), plain.encode(rgb, regions)
        assert [o.region_index for o in got.objects] == [o.region_index for o in base.objects] == [0, 1, 2]
        colours = np.stack([colour_descriptor(rgb, region_pixels(o.bbox, mask if o.region_index == 2 else None, 480, 640))
                            for o in base.objects])
        expected = fuse_colour(np.stack([o.descriptor for o in base.objects]), colours, 0.3)
        np.testing.assert_allclose(np.stack([o.descriptor for o in got.objects]), expected, atol=1e-6)
        # The regions' colours differ, so their colour parts do.
        assert np.abs(colours[0] - colours[2]).max() > 0.05
        whole, whole_plain = coloured.encode(rgb), plain.encode(rgb)
        np.testing.assert_array_equal(whole.objects[0].descriptor, whole_plain.objects[0].descriptor)
        with pytest.raises(ValueError, match="colour weight"):
            EncoderPipeline(object_colour=1.0)
        # Grey-world balancing: named in the encoder, each region's colour balanced by its frame's gains.
        grey = EncoderPipeline(object_colour=0.3, object_colour_grey_world=True)
        assert grey.object_encoder_version == plain.object_encoder_version + ";colour=0.3,grey-world"
        assert EncoderPipeline(object_colour_grey_world=True).object_encoder_version == plain.object_encoder_version
        gains = grey_world_gains(rgb)
        balanced = np.stack([colour_descriptor(rgb, region_pixels(o.bbox, mask if o.region_index == 2 else None, 480, 640),
                                               gains) for o in base.objects])
        np.testing.assert_allclose(np.stack([o.descriptor for o in grey.encode(rgb, regions).objects]),
                                   fuse_colour(np.stack([o.descriptor for o in base.objects]), balanced, 0.3), atol=1e-6)
    finally:
        torch.set_num_threads(before)


def test_server_with_colour_on(tmp_path, server_factory, rgb):
    """A real server with AIRCODE_OBJECT_COLOUR: /healthz names the encoding and mixes its default
    min_score, a posted object finds itself, and its objects are another encoder's to a server
    without colour. A weight out of range stops the server at start with the setting's name."""
    from aircode_client import Client
    from aircode_server.encoder.regions import (
        OBJECT_KEYPOINT_CONF,
        OBJECT_SCALES,
        object_encoding_key,
    )

    data = tmp_path / "data"
    srv = server_factory(data, extra_env=ops_server_env(AIRCODE_OBJECT_COLOUR="0.3"))
    with Client(srv.url) as db:
        health = db.health()
        assert health.object_encoder.endswith(";boxes=owned;colour=0.3")
        key = object_encoding_key(OBJECT_SCALES, OBJECT_KEYPOINT_CONF["sift"])
        aircode_threshold = health.model_card["object_scales"]["thresholds"][key]
        assert health.min_score == pytest.approx(colour_threshold(aircode_threshold, 0.3))
        assert health.min_score > aircode_threshold  # colour similarities of unrelated objects run high
        _, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        posted = db.add_frame(png.tobytes(), robot_id="r1", map_id="lab", timestamp=1.0,
                              pose={"position": [0, 0, 0], "orientation": [0, 0, 0, 1]},
                              regions=[{"bbox": [60, 60, 300, 400]}, {"bbox": [320, 200, 600, 470]}])
        assert len(posted.objects) == 2
        hits = db.query_objects(png.tobytes(), regions=[{"bbox": [60, 60, 300, 400]}], k=2, min_score=-1.0)
        top = hits.objects[0].matches[0]
        assert top.object_id == posted.objects[0].object_id and top.score == pytest.approx(1.0, abs=1e-3)
    srv.stop()
    plain = server_factory(data, extra_env=ops_server_env())
    health = httpx.get(plain.url + "/healthz").json()
    assert not health["object_encoder"].endswith("colour=0.3")
    assert health["objects_other_encoders"] == 2
    plain.stop()
    with pytest.raises(RuntimeError, match="object_colour"):
        server_factory(tmp_path / "bad", extra_env=ops_server_env(AIRCODE_OBJECT_COLOUR="1.5"))


@pytest.mark.skipif(not (SHARED / "mot_tud_pets").is_dir(), reason="shared datasets not available")
def test_eval_object_colour_option(tmp_path):
    """``aircode-db eval --object-colour W`` fuses every method's matching descriptors with colour and
    mixes its thresholds alike; a weight out of range is refused."""
    from aircode_server.evaluation.run import eval_main

    common = ["--datasets", "mot", "--data-root", str(SHARED), "--gaps", "1", "--max-frames", "3", "--methods",
              "meanpool", "--calibrate", "none", "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--threads", "1"]
    assert eval_main([*common, "--out", str(tmp_path / "plain")]) == 0
    assert eval_main([*common, "--out", str(tmp_path / "colour"), "--object-colour", "0.5"]) == 0
    plain = json.loads((tmp_path / "plain" / "results.json").read_text())
    colour = json.loads((tmp_path / "colour" / "results.json").read_text())
    assert colour["config"]["object_colour"] == 0.5 and colour["matching"]["mot"]["object_colour"] == 0.5
    a, b = (r["matching"]["mot"]["gaps"]["1"] for r in (plain, colour))
    assert a["num_pairs"] == b["num_pairs"] and a["num_positives"] == b["num_positives"]
    assert a["methods"]["meanpool"]["ap"] != b["methods"]["meanpool"]["ap"]
    assert eval_main([*common, "--out", str(tmp_path / "bad"), "--object-colour", "1"]) == 2
    assert eval_main([*common, "--out", str(tmp_path / "grey"), "--object-colour", "0.5", "--object-colour-grey-world"]) == 0
    grey = json.loads((tmp_path / "grey" / "results.json").read_text())
    assert grey["config"]["object_colour_grey_world"] is True and grey["matching"]["mot"]["object_colour_grey_world"]
    assert grey["matching"]["mot"]["gaps"]["1"]["methods"]["meanpool"]["ap"] != b["methods"]["meanpool"]["ap"]
    # bench/colour_cue.py scores the same fusion on the same pairs (one run, a row per weight).
    spec = importlib.util.spec_from_file_location("colour_cue", ROOT / "bench" / "colour_cue.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.json"
    assert bench.main(["--datasets", "mot", "--data-root", str(SHARED), "--gaps", "1", "--max-frames", "3",
                       "--weights-list", "0.5", "--cache-dir", str(tmp_path / "cache"), "--out", str(out)]) == 0
    ap = json.loads(out.read_text())["datasets"]["mot"]["ap"]
    assert set(ap) == {"colour", "aircode", "aircode+C0.5", "meanpool", "meanpool+C0.5"}
    assert ap["meanpool+C0.5"][0] == pytest.approx(b["methods"]["meanpool"]["ap"])
    assert ap["meanpool"][0] == pytest.approx(a["methods"]["meanpool"]["ap"])
    # --white-balance shifts the colour of odd frames only: the colour row moves, AirCode's does not.
    assert bench.main(["--datasets", "mot", "--data-root", str(SHARED), "--gaps", "1", "--max-frames", "3",
                       "--weights-list", "0.5", "--white-balance", "1.25", "0.8", "--cache-dir", str(tmp_path / "cache"),
                       "--out", str(out)]) == 0
    shifted = json.loads(out.read_text())["datasets"]["mot"]["ap"]
    assert shifted["aircode"] == ap["aircode"] and shifted["colour"][0] < ap["colour"][0]


def test_grey_world_without_colour_is_named_at_start(tmp_path, caplog):
    """Grey-world balancing alone colours nothing; the server says so at start."""
    import torch
    from aircode_server.app import create_app
    from aircode_server.config import Settings
    from fastapi.testclient import TestClient

    said = "AIRCODE_OBJECT_COLOUR_GREY_WORLD is set but AIRCODE_OBJECT_COLOUR is 0"
    try:
        for name, extra, warned in (("alone", {}, True), ("with", {"object_colour": 0.2}, False)):
            caplog.clear()
            app = create_app(Settings(data_dir=tmp_path / name, object_colour_grey_world=True, **extra))
            with caplog.at_level("WARNING", logger="aircode_server"), TestClient(app) as client:
                encoder = client.get("/healthz").json()["object_encoder"]
            assert (said in caplog.text) == warned
            assert ("colour" not in encoder) if warned else encoder.endswith(";colour=0.2,grey-world")
    finally:
        torch.set_flush_denormal(False)
