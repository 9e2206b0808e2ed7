"""End to end: a real uvicorn server on loopback, a real SQLite file and FAISS index, the real SDK."""

from __future__ import annotations


import httpx
import numpy as np
import pytest

from aircode_client import AirCodeAPIError, Client
from aircode_server.samples import changed_view, encode_jpeg, encode_png, load_photo_scenes, render_scene
from conftest import SHARED

pytestmark = pytest.mark.integration

N_SCENES = 4


@pytest.fixture(scope="module")
def scenes():
    """Real photos (coco128 val2017, never trained on) when the shared data is there, else
    rendered scenes; either way 3 objects per frame."""
    photos = _photos()
    return photos if photos else [render_scene(seed) for seed in range(N_SCENES)]


def _photos():
    coco = SHARED / "coco128"
    photos = load_photo_scenes(coco, N_SCENES) if coco.is_dir() else []
    return photos if len(photos) == N_SCENES else None


# The shipped encoder is trained on photos; rendered flat-colour scenes share one vocabulary
# of shapes, which makes them a poor test of descriptor quality (mean-pooled RootSIFT and
# AirCode both get ~70-80 % top-1 there), so quality is checked on real photos only.
needs_photos = pytest.mark.skipif(
    not (SHARED / "coco128").is_dir(), reason="descriptor-quality checks need ../shared/datasets/coco128 photos"
)


@pytest.fixture(scope="module")
def live(tmp_path_factory, scenes):
    """One server with the sample scenes ingested, shared by the tests of this module."""
    from conftest import ServerProcess

    data_dir = tmp_path_factory.mktemp("live") / "data"
    srv = ServerProcess(data_dir).start()
    db = Client(srv.url, timeout=60)
    created = []
    for i, sc in enumerate(scenes):
        regions = [{"bbox": b, "label": l, "track_id": j} for j, (b, l) in enumerate(zip(sc.boxes, sc.labels))]
        created.append(
            db.add_frame(encode_jpeg(sc.image), robot_id=f"robot-{i % 2}", map_id="lab", pose=sc.pose,
                         timestamp=1000.0 + i, regions=regions)
        )
    yield srv, db, created
    db.close()
    srv.stop()


def test_health_reports_trained_weights(live):
    srv, db, created = live
    h = db.health()
    assert h.status == "ok"
    assert h.keypoints == "sift"
    assert h.weights.startswith("aircode-sift128-") and not h.weights.endswith("untrained")
    assert h.objects == sum(len(c.objects) for c in created)


def test_ingest_reports_objects_and_skips(live, scenes):
    srv, db, created = live
    for c in created:
        assert len(c.objects) == 3
        assert all(o.num_keypoints >= 5 for o in c.objects)
    frame = db.get_frame(created[0].frame_id)
    assert frame.map_id == "lab" and frame.robot_id == "robot-0"
    assert frame.pose is not None and len(frame.objects) == 3
    assert (frame.height, frame.width) == scenes[0].image.shape[:2]


def test_tiny_and_outside_regions_are_skipped_with_reason(live, scenes):
    srv, db, _ = live
    sc = scenes[0]
    res = db.add_frame(
        sc.image, robot_id="robot-x", map_id="scratch",
        regions=[{"bbox": sc.boxes[0]}, {"bbox": [0, 0, 3, 3]}, {"bbox": [5000, 5000, 6000, 6000]}],
    )
    assert [o.region_index for o in res.objects] == [0]
    reasons = {s.region_index: s.reason for s in res.skipped}
    assert set(reasons) == {1, 2}
    assert "key-point" in reasons[1]
    assert "outside" in reasons[2]
    db.delete_frame(res.frame_id)


@needs_photos
def test_revisit_finds_the_stored_object_in_a_changed_view(live, scenes):
    """Through the server: each stored object comes back among the top 3 for its changed view,
    with its frame, pose and map, and first for at least 11 of the 12. Trained weights miss
    ~3 % of such queries (4 of the 126 in test_descriptor_quality, where the quality floor
    is), so demanding 12 of 12 would pass or fail on one near-tie between two large boxes."""
    srv, db, created = live
    firsts, misses = 0, []
    for i, sc in enumerate(scenes):
        view = changed_view(sc, seed=100 + i)
        res = db.query_objects(encode_png(view.image), regions=[{"bbox": b} for b in view.boxes], k=3, min_score=-1.0,
                               map_id="lab")
        assert len(res.objects) == 3
        for j, obj in enumerate(res.objects):
            want = created[i].objects[j].object_id
            found = [m for m in obj.matches if m.object_id == want]
            assert found, (i, j, [(m.object_id, m.score) for m in obj.matches])
            assert found[0].frame_id == created[i].frame_id
            assert found[0].pose is not None and found[0].map_id == "lab"
            if obj.matches[0].object_id == want:
                firsts += 1
            else:
                misses.append((i, j, [(m.object_id, round(m.score, 3)) for m in obj.matches]))
    assert firsts >= 11, misses


@needs_photos
def test_relocalize_returns_the_stored_frame_first(live, scenes):
    srv, db, created = live
    for i, sc in enumerate(scenes):
        view = changed_view(sc, seed=200 + i)
        res = db.relocalize(view.image, regions=[{"bbox": b} for b in view.boxes], top_n=3, map_id="lab", min_score=0.0)
        assert res.candidates, "no candidates"
        best = res.candidates[0]
        assert best.frame_id == created[i].frame_id
        assert best.pose is not None
        np.testing.assert_allclose(best.pose.position, sc.pose["position"], atol=1e-9)
        assert len(best.pairs) >= 2


SCANNET = SHARED / "superglue_assets" / "assets" / "scannet_sample_images"


@pytest.mark.skipif(not SCANNET.is_dir(), reason="needs ../shared/datasets/superglue_assets (ScanNet pairs)")
def test_region_less_relocalization_ranks_by_default(live, scenes):
    """Relocalizing a frame sent without regions ranks the stored frames with no threshold
    (AIRCODE_FRAME_MIN_SCORE -1): whole frames of one place seen from far apart score below the
    objects' match threshold, which would drop a true revisit. Regions keep that threshold."""
    _, db, _ = live
    stored = db.add_frame((SCANNET / "scene0711_00_frame-001680.jpg").read_bytes(), robot_id="robot-s",
                          map_id="scannet", timestamp=5.0)
    query = (SCANNET / "scene0711_00_frame-001995.jpg").read_bytes()  # the same place, far apart
    default = db.relocalize(query, map_id="scannet", top_n=3).candidates
    ranked = db.relocalize(query, map_id="scannet", top_n=3, min_score=-1.0).candidates
    assert [c.frame_id for c in default] == [c.frame_id for c in ranked] == [stored.frame_id]
    assert default[0].score == pytest.approx(ranked[0].score)
    assert db.relocalize(query, map_id="scannet", min_score=0.99).candidates == []  # a named threshold applies
    health = db.health()
    # Regions are described at the object scales under the objects' key-point conf, whose
    # validated threshold the card holds.
    threshold = health.model_card["object_scales"]["thresholds"]["1,0.71,0.5,0.35;contrast_threshold:0.02,max_keypoints:-1"]
    assert health.min_score == pytest.approx(threshold) and threshold != health.model_card["threshold"]
    view = changed_view(scenes[0], seed=200)
    boxes = {"regions": [{"bbox": b} for b in view.boxes], "top_n": 4, "map_id": "lab"}
    with_regions = db.relocalize(view.image, **boxes).candidates
    assert with_regions == db.relocalize(view.image, min_score=threshold, **boxes).candidates
    assert all(p.score >= threshold for c in with_regions for p in c.pairs)
    assert len(db.relocalize(view.image, min_score=-1.0, **boxes).candidates) >= len(with_regions)


def test_frames_are_listed_in_pages_with_filters(live, scenes):
    _, db, _ = live
    made = []
    for i in range(5):
        sc = scenes[i % len(scenes)]
        made.append(db.add_frame(encode_jpeg(sc.image), robot_id=f"lister-{i % 2}", map_id="listing", timestamp=50.0 + i,
                                 pose=sc.pose, regions=[{"bbox": b} for b in sc.boxes]))
    ids = [f.frame_id for f in made]
    pages, after = [], 0
    while True:
        page = db.list_frames(map_id="listing", limit=2, after=after)
        pages.append([f.frame_id for f in page.frames])
        if page.next_after is None:
            break
        after = page.next_after
    assert pages == [ids[:2], ids[2:4], ids[4:]]
    first = db.list_frames(map_id="listing", limit=1).frames[0]
    assert (first.robot_id, first.map_id, first.timestamp) == ("lister-0", "listing", 50.0)
    assert first.num_objects == len(made[0].objects) and first.pose.position == pytest.approx(scenes[0].pose["position"])
    assert [f.frame_id for f in db.list_frames(map_id="listing", robot_id="lister-1").frames] == [ids[1], ids[3]]
    assert [f.frame_id for f in db.list_frames(map_id="listing", time_min=51.0, time_max=53.0).frames] == ids[1:4]
    assert db.list_frames(map_id="listing", after=ids[-1]).frames == []
    everything = db.list_frames(limit=1000).frames
    assert set(ids) <= {f.frame_id for f in everything} and [f.frame_id for f in everything] == sorted(f.frame_id for f in everything)
    db.delete_frame(ids[2])
    assert [f.frame_id for f in db.list_frames(map_id="listing").frames] == ids[:2] + ids[3:]
    for bad in ({"limit": 0}, {"limit": 1001}, {"after": -1}, {"map_id": "no spaces"}, {"radius": 3}):
        r = httpx.get(f"{db.base_url}/v1/frames", params=bad)
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["error"]["code"]


def test_a_map_is_deleted_with_its_frames_in_one_step(live, scenes):
    _, db, _ = live
    before = db.stats()
    made = [db.add_frame(encode_jpeg(sc.image), robot_id="doomed-robot", map_id="doomed", timestamp=70.0 + i,
                         regions=[{"bbox": b} for b in sc.boxes]) for i, sc in enumerate(scenes[:2])]
    n_objects = sum(len(f.objects) for f in made)
    assert db.stats().per_map["doomed"] == {"frames": 2, "objects": n_objects}
    gone = db.delete_map("doomed")
    assert (gone.map_id, gone.frames_deleted, gone.objects_deleted) == ("doomed", 2, n_objects)
    after = db.stats()
    assert "doomed" not in after.per_map and after.maps == before.maps
    assert (after.frames, after.objects, after.index_size) == (before.frames, before.objects, before.index_size)
    assert db.list_frames(map_id="doomed").frames == []
    for f in made:
        with pytest.raises(AirCodeAPIError) as info:
            db.get_frame(f.frame_id)
        assert info.value.status == 404
    hits = db.query_objects(scenes[0].image, regions=[{"bbox": b} for b in scenes[0].boxes], k=5, min_score=-1.0)
    assert not {m.frame_id for o in hits.objects for m in o.matches} & {f.frame_id for f in made}
    for bad, status in (("doomed", 404), ("never-made", 404), ("no spaces", 422), ("x" * 129, 422)):
        with pytest.raises(AirCodeAPIError) as info:
            db.delete_map(bad)
        assert info.value.status == status and info.value.message, (bad, info.value)


def test_filters_apply_inside_the_search(live, scenes):
    srv, db, created = live
    view = changed_view(scenes[1], seed=7)
    res = db.query_objects(view.image, regions=[{"bbox": view.boxes[0]}], k=5, min_score=-1.0, robot_id="robot-0")
    assert res.objects[0].matches, "robot filter returned nothing"
    assert all(m.robot_id == "robot-0" for m in res.objects[0].matches)
    assert len(res.objects[0].matches) == 5  # robot-0 has 6 objects: the filter must not shrink k
    res = db.query_objects(view.image, regions=[{"bbox": view.boxes[0]}], k=5, min_score=-1.0,
                           exclude_frame_ids=[created[1].frame_id])
    assert all(m.frame_id != created[1].frame_id for m in res.objects[0].matches)
    res = db.query_objects(view.image, k=5, min_score=-1.0, map_id="no-such-map")
    assert all(not o.matches for o in res.objects)


def test_whole_frame_region_when_none_given(live, scenes):
    srv, db, _ = live
    res = db.query_objects(scenes[2].image, k=1, min_score=-1.0)
    assert len(res.objects) == 1
    h, w = scenes[2].image.shape[:2]
    assert res.objects[0].bbox == [0.0, 0.0, float(w), float(h)]


BAD_REQUESTS = [
    ("not an image", b"hello world", {"robot_id": "r"}, 422, "invalid_image"),
    ("truncated jpeg", "TRUNCATED", {"robot_id": "r"}, 422, "invalid_image"),
    ("malformed metadata", "PNG", "{not json", 422, "invalid_metadata"),
    ("metadata not an object", "PNG", "[1, 2]", 422, "invalid_metadata"),
    ("missing robot_id", "PNG", {"map_id": "m"}, 422, "invalid_metadata"),
    ("NaN in pose", "PNG", '{"robot_id": "r", "pose": {"position": [0, NaN, 0], "orientation": [0, 0, 0, 1]}}', 422, "invalid_metadata"),
    ("non-unit quaternion", "PNG", {"robot_id": "r", "pose": {"position": [0, 0, 0], "orientation": [0, 0, 0, 3]}}, 422, "invalid_metadata"),
    ("inverted bbox", "PNG", {"robot_id": "r", "regions": [{"bbox": [50, 50, 10, 10]}]}, 422, "invalid_metadata"),
    ("unknown field", "PNG", {"robot_id": "r", "colour": "red"}, 422, "invalid_metadata"),
    ("bad map id", "PNG", {"robot_id": "r", "map_id": "../etc"}, 422, "invalid_metadata"),
]


@pytest.mark.parametrize("name,image,meta,status,code", BAD_REQUESTS, ids=[b[0] for b in BAD_REQUESTS])
def test_bad_ingest_gets_4xx_and_writes_nothing(live, scenes, name, image, meta, status, code):
    import json

    import httpx

    srv, db, _ = live
    before = db.stats()
    good = encode_jpeg(scenes[0].image)
    if image == "PNG":
        image = encode_png(scenes[0].image)
    elif image == "TRUNCATED":
        image = good[: len(good) // 2]
    meta_bytes = meta.encode() if isinstance(meta, str) else json.dumps(meta).encode()
    r = httpx.post(srv.url + "/v1/frames", files={"image": ("f", image, "image/jpeg"), "metadata": ("m", meta_bytes, "application/json")}, timeout=60)
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"]["code"] == code, body
    assert body["error"]["message"]
    after = db.stats()
    assert (after.frames, after.objects, after.index_size) == (before.frames, before.objects, before.index_size)


def test_sdk_raises_one_error_type_with_status_code_and_message(live):
    srv, db, _ = live
    with pytest.raises(AirCodeAPIError) as info:
        db.get_frame(987654)
    assert info.value.status == 404 and info.value.code == "not_found" and "987654" in info.value.message
    with pytest.raises(AirCodeAPIError) as info:
        db.delete_frame(987654)
    assert info.value.status == 404
    with pytest.raises(AirCodeAPIError) as info:
        db.add_frame(b"GIF89a not really", robot_id="r")
    assert info.value.status == 422 and info.value.code == "invalid_image"


def test_missing_parts_and_wrong_content_type(live):
    import httpx

    srv, db, _ = live
    before = db.stats()
    r = httpx.post(srv.url + "/v1/frames", files={"metadata": ("m", b'{"robot_id": "r"}', "application/json")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "missing_part" and "image" in r.json()["error"]["message"]
    r = httpx.post(srv.url + "/v1/frames", json={"robot_id": "r"})
    assert r.status_code == 415 and r.json()["error"]["code"] == "unsupported_media_type"
    r = httpx.post(srv.url + "/v1/query/objects", files={"image": ("f", b"\x89PNG\r\n\x1a\nxx", "image/png")})
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_image"
    r = httpx.get(srv.url + "/v1/frames/abc")
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
    after = db.stats()
    assert (after.frames, after.objects) == (before.frames, before.objects)


def test_query_limits(live, scenes):
    srv, db, _ = live
    with pytest.raises(AirCodeAPIError) as info:
        db.query_objects(scenes[0].image, k=10_000)
    assert info.value.status == 422 and "max_k" in info.value.message
    with pytest.raises(AirCodeAPIError) as info:
        db.relocalize(scenes[0].image, top_n=0)
    assert info.value.status == 422


def test_delete_then_restart_gives_same_answers(tmp_path, server_factory, scenes):
    srv = server_factory(tmp_path / "data")
    with Client(srv.url, timeout=60) as db:
        ids = []
        for sc in scenes[:3]:
            ids.append(db.add_frame(sc.image, robot_id="r", map_id="m", pose=sc.pose,
                                    regions=[{"bbox": b} for b in sc.boxes]))
        db.delete_frame(ids[1].frame_id)
        with pytest.raises(AirCodeAPIError):
            db.get_frame(ids[1].frame_id)
        view = changed_view(scenes[0], seed=5)
        q = dict(regions=[{"bbox": b} for b in view.boxes], k=4, min_score=-1.0)
        before = db.query_objects(view.image, **q)
        reloc_before = db.relocalize(view.image, regions=q["regions"], min_score=0.0)
        stats_before = db.stats()
        assert stats_before.frames == 2 and stats_before.objects == 6 and stats_before.index_size == 6
        deleted_ids = {o.object_id for o in ids[1].objects}
        assert not any(m.object_id in deleted_ids for o in before.objects for m in o.matches)
    srv.stop()
    srv.start()
    with Client(srv.url, timeout=60) as db:
        stats_after = db.stats()
        # Same counts and index; only what the store did with the index file at open differs.
        assert stats_before.index_status.action == "created" and stats_after.index_status.action == "loaded"
        assert stats_after.model_dump(exclude={"index_status"}) == stats_before.model_dump(exclude={"index_status"})
        after = db.query_objects(view.image, **q)
        assert [[m.object_id for m in o.matches] for o in after.objects] == [[m.object_id for m in o.matches] for o in before.objects]
        np.testing.assert_allclose(
            [m.score for o in after.objects for m in o.matches], [m.score for o in before.objects for m in o.matches], atol=1e-5
        )
        assert [c.frame_id for c in db.relocalize(view.image, regions=q["regions"], min_score=0.0).candidates] == [
            c.frame_id for c in reloc_before.candidates
        ]


def test_index_file_lost_is_rebuilt_from_sqlite(tmp_path, server_factory, scenes):
    srv = server_factory(tmp_path / "data")
    with Client(srv.url, timeout=60) as db:
        fr = db.add_frame(scenes[0].image, robot_id="r", regions=[{"bbox": b} for b in scenes[0].boxes])
    srv.stop()
    for f in (tmp_path / "data").glob("index*"):
        f.unlink()
    srv.start()
    with Client(srv.url, timeout=60) as db:
        assert db.stats().index_size == 3
        res = db.query_objects(scenes[0].image, regions=[{"bbox": scenes[0].boxes[0]}], k=1, min_score=-1.0)
        assert res.objects[0].matches[0].object_id == fr.objects[0].object_id
