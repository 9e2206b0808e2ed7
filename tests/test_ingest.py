"""aircode-ingest: a recorded sequence with a TUM trajectory, posted to a real server."""

from __future__ import annotations

import json

import pytest
from aircode_client import Client
from aircode_client.ingest import (
    TimedPose,
    coco_polygon,
    collect_images,
    main,
    nearest_pose,
    read_coco_regions,
    read_tum_trajectory,
    stem_timestamp,
)
from aircode_server.samples import encode_png, render_scene
from conftest import ServerProcess, free_port, ops_server_env

STAMPS = [1341847980.722988, 1341847981.726650, 1341847982.730674, 1341847983.734372]


def test_tum_trajectory_is_read_sorted_and_bad_lines_are_named(tmp_path):
    path = tmp_path / "groundtruth.txt"
    path.write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
                    "2.0 1 2 3 0 0 0 1\n\n1.5 0.5 0 0 0 0 0.7071068 0.7071068\n")
    poses = read_tum_trajectory(path)
    assert [p.timestamp for p in poses] == [1.5, 2.0]
    assert poses[1] == TimedPose(2.0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    path.write_text("1.0 1 2 3 0 0 0 1\n1.1 1 2 3 0 0 1\n")
    with pytest.raises(ValueError, match=r"groundtruth.txt:2: expected 'timestamp tx ty tz qx qy qz qw', got 7"):
        read_tum_trajectory(path)
    path.write_text("1.0 1 2 x 0 0 0 1\n")
    with pytest.raises(ValueError, match=r":1: not a number"):
        read_tum_trajectory(path)


def test_nearest_pose_within_max_dt():
    poses = [TimedPose(t, (t, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for t in (1.0, 2.0, 3.0)]
    times = [p.timestamp for p in poses]
    assert nearest_pose(poses, times, 1.99, 0.02).timestamp == 2.0
    assert nearest_pose(poses, times, 2.015, 0.02).timestamp == 2.0
    assert nearest_pose(poses, times, 0.99, 0.02).timestamp == 1.0  # before the first
    assert nearest_pose(poses, times, 3.01, 0.02).timestamp == 3.0  # after the last
    assert nearest_pose(poses, times, 2.5, 0.02) is None
    assert nearest_pose(poses, times, 2.4, 0.5).timestamp == 2.0
    assert nearest_pose([], [], 1.0, 1.0) is None


def test_timestamps_from_names_and_images_in_name_order(tmp_path):
    from pathlib import Path

    assert stem_timestamp(Path("rgb/1341847980.722988.png")) == 1341847980.722988
    assert stem_timestamp(Path("frame_0001.jpg")) is None
    assert stem_timestamp(Path("nan.png")) is None
    for name in ("b.png", "a.jpg", "notes.txt", "c.JPEG"):
        (tmp_path / name).write_bytes(b"x")
    one = tmp_path / "one.png"
    one.write_bytes(b"x")
    assert [p.name for p in collect_images([str(tmp_path)])] == ["a.jpg", "b.png", "c.JPEG", "one.png"]
    assert collect_images([str(one)]) == [one]
    with pytest.raises(FileNotFoundError, match="missing.png"):
        collect_images([str(tmp_path / "missing.png")])


@pytest.fixture
def sequence(tmp_path):
    """A TUM-style folder: rgb/<timestamp>.png and a trajectory whose poses are 5 ms off the
    images', except the last image, which has none within 20 ms."""
    rgb = tmp_path / "rgb"
    rgb.mkdir()
    scenes = [render_scene(seed) for seed in range(len(STAMPS))]
    for stamp, scene in zip(STAMPS, scenes):
        (rgb / f"{stamp:.6f}.png").write_bytes(encode_png(scene.image))
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i, stamp in enumerate(STAMPS[:-1]):
        lines.append(f"{stamp + 0.005:.6f} {i} {2 * i} 0.5 0 0 0.3826834 0.9238795")
    (tmp_path / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return tmp_path, scenes


def test_ingest_posts_a_sequence_with_its_poses(tmp_path, sequence, capsys):
    folder, scenes = sequence
    srv = ServerProcess(tmp_path / "data", extra_env=ops_server_env(AIRCODE_FRAME_SCALES="[1]")).start()
    try:
        manifest = folder / "manifest.jsonl"
        rc = main([str(folder / "rgb"), "--url", srv.url, "--robot-id", "r1", "--map-id", "office",
                   "--poses", str(folder / "groundtruth.txt"), "--manifest", str(manifest), "--no-progress"])
        assert rc == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary == {"images": 4, "posted": 4, "objects": 4, "skipped": 0, "refused": 0, "without_pose": 1,
                           "robot_id": "r1", "map_id": "office"}
        rows = [json.loads(line) for line in manifest.read_text().splitlines()]
        assert [r["timestamp"] for r in rows] == STAMPS
        with Client(srv.url, timeout=60) as db:
            for i, row in enumerate(rows):
                frame = db.get_frame(row["frame_id"])
                assert frame.robot_id == "r1" and frame.map_id == "office"
                assert frame.timestamp == pytest.approx(STAMPS[i], abs=1e-6)
                if i < 3:
                    assert frame.pose.position == pytest.approx([i, 2 * i, 0.5])
                    assert frame.pose.orientation == pytest.approx([0, 0, 0.3826834, 0.9238795], abs=1e-6)
                else:
                    assert frame.pose is None and row["pose"] is None
            best = db.relocalize(encode_png(scenes[1].image), map_id="office", top_n=1).candidates[0]
            assert best.frame_id == rows[1]["frame_id"] and best.pose.position == pytest.approx([1, 2, 0.5])

        # --require-pose skips the image without one; --every 2 posts images 0 and 2.
        rc = main([str(folder / "rgb"), "--url", srv.url, "--robot-id", "r2", "--poses", str(folder / "groundtruth.txt"),
                   "--require-pose", "--every", "3", "--no-progress"])
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 0 and summary["images"] == 2 and summary["posted"] == 1 and summary["skipped"] == 1

        # A file the server cannot decode is refused (4xx) and named; the others still land.
        (folder / "rgb" / "1341847984.000000.png").write_bytes(b"not an image")
        rc = main([str(folder / "rgb"), "--url", srv.url, "--robot-id", "r3", "--no-progress"])
        captured = capsys.readouterr()
        summary = json.loads(captured.out.strip().splitlines()[-1])
        assert rc == 1 and summary["posted"] == 4 and summary["refused"] == 1
        assert "1341847984.000000.png: 4" in captured.err
    finally:
        srv.stop()


def test_ingest_refuses_bad_arguments_and_stops_when_the_server_is_gone(tmp_path, sequence, capsys):
    folder, _ = sequence
    named = tmp_path / "frame_0001.png"
    named.write_bytes((folder / "rgb" / f"{STAMPS[0]:.6f}.png").read_bytes())
    assert main([str(named), "--robot-id", "r", "--poses", str(folder / "groundtruth.txt")]) == 2
    assert "--poses needs each image's timestamp as its file name" in capsys.readouterr().err
    assert main([str(tmp_path / "missing"), "--robot-id", "r"]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "--robot-id", "r"]) == 2
    assert "no images found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(folder / "rgb"), "--robot-id", "r", "--every", "0"])
    rc = main([str(folder / "rgb"), "--robot-id", "r", "--url", f"http://127.0.0.1:{free_port()}", "--no-progress"])
    assert rc == 1 and "stopped after 0 frames" in capsys.readouterr().err


def _triangle(b):
    """The half of box ``b`` above its diagonal, as a COCO polygon (flat x, y list)."""
    return [b[0], b[1], b[2], b[1], b[0], b[3]]


def _coco(path, scenes, with_regions, polygons=()):
    """Detections of the scenes ``with_regions`` by box; those of the scenes in ``polygons`` also
    carry a one-polygon segmentation (the box's upper-left triangle)."""
    images = [{"id": i + 1, "file_name": f"rgb/{STAMPS[i]:.6f}.png"} for i in range(len(STAMPS))]
    annotations = [{"image_id": i + 1, "bbox": [b[0], b[1], b[2] - b[0], b[3] - b[1]], "category_id": 3, "track_id": 10 * i + j,
                    "score": 0.9, **({"segmentation": [_triangle(b)]} if i in polygons else {})}
                   for i in with_regions for j, b in enumerate(scenes[i].boxes)]
    annotations.append({"image_id": 1, "bbox": [0, 0, 5, 5], "category_id": 3, "score": 0.1})  # a weak detection
    path.write_text(json.dumps({"images": images, "annotations": annotations, "categories": [{"id": 3, "name": "car"}]}))
    return path


def test_coco_regions_are_read_by_file_name(tmp_path, sequence):
    _, scenes = sequence
    path = _coco(tmp_path / "dets.json", scenes, [0, 2])
    regions = read_coco_regions(path, min_score=0.5)
    assert sorted(regions) == [f"{STAMPS[0]:.6f}.png", f"{STAMPS[2]:.6f}.png"]
    first = regions[f"{STAMPS[0]:.6f}.png"]
    b = scenes[0].boxes[0]
    assert first[0] == {"bbox": pytest.approx([b[0], b[1], b[2], b[3]]), "label": "car", "track_id": 0}
    assert len(first) == len(scenes[0].boxes)
    assert len(read_coco_regions(path)[f"{STAMPS[0]:.6f}.png"]) == len(scenes[0].boxes) + 1  # the weak one too
    for text, needle in (("[]", "not a COCO-style regions file"), ('{"images": [{"id": 1}]}', "KeyError"),
                         ('{"images": [], "annotations": [{"image_id": 1, "bbox": [0, 0, 1, 1]}]}', "KeyError"),
                         ('{"images": [{"id": 1, "file_name": "a.png"}], "annotations": [{"image_id": 1, "bbox": [0, 0, 0, 1]}]}',
                          "empty bbox")):
        path.write_text(text)
        with pytest.raises(ValueError, match=needle):
            read_coco_regions(path)


def test_coco_segmentations_become_polygons_when_they_are_one_polygon(tmp_path, sequence):
    _, scenes = sequence
    path = _coco(tmp_path / "dets.json", scenes, [0, 2], polygons=[0])
    b = scenes[0].boxes[0]
    auto = read_coco_regions(path, min_score=0.5)
    assert auto[f"{STAMPS[0]:.6f}.png"][0] == {"polygon": [[b[0], b[1]], [b[2], b[1]], [b[0], b[3]]], "label": "car", "track_id": 0}
    assert all("bbox" in r for r in auto[f"{STAMPS[2]:.6f}.png"])  # no segmentation: the box
    assert all("bbox" in r and "polygon" not in r for r in read_coco_regions(path, 0.5, "bbox")[f"{STAMPS[0]:.6f}.png"])
    # Several parts or a run-length mask: the box, as the wire region holds one polygon.
    assert coco_polygon([_triangle(b), _triangle(b)], 0) is None
    assert coco_polygon({"counts": [3, 4], "size": [8, 8]}, 0) is None
    assert coco_polygon(None, 0) is None
    for bad in ([[0, 0, 1, 1, 2]], [[0, 0, 1, 1]], [[0, 0, 1, 1, 2, "nan"]]):
        with pytest.raises(ValueError, match="annotation 7: a segmentation polygon"):
            coco_polygon(bad, 7)
    with pytest.raises(ValueError, match="region shape"):
        read_coco_regions(path, shape="mask")


def test_ingest_posts_regions_so_revisit_finds_the_objects(tmp_path, sequence, capsys):
    folder, scenes = sequence
    dets = _coco(folder / "dets.json", scenes, [0, 1, 2], polygons=[2])
    # Objects keep up to 512 key-points here, so that a box's count below is not the 128 cap.
    env = ops_server_env(AIRCODE_FRAME_SCALES="[1]", AIRCODE_OBJECT_MAX_KEYPOINTS="512")
    srv = ServerProcess(tmp_path / "data", extra_env=env).start()
    try:
        manifest = folder / "m.jsonl"
        assert main([str(folder / "rgb"), "--url", srv.url, "--robot-id", "r1", "--regions", str(dets), "--min-score", "0.5",
                     "--manifest", str(manifest), "--no-progress"]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["posted"] == 4 and summary["objects"] == sum(len(scenes[i].boxes) for i in range(3)) + 1
        rows = [json.loads(line) for line in manifest.read_text().splitlines()]
        with Client(srv.url, timeout=60) as db:
            boxed = db.get_frame(rows[1]["frame_id"])
            assert [(o.label, o.track_id) for o in boxed.objects] == [("car", 10 + j) for j in range(len(scenes[1].boxes))]
            assert len(db.get_frame(rows[3]["frame_id"]).objects) == 1  # no regions: the whole frame
            hits = db.query_objects(encode_png(scenes[1].image), regions=[{"bbox": b} for b in scenes[1].boxes], k=1)
            assert [o.matches[0].frame_id for o in hits.objects] == [rows[1]["frame_id"]] * len(scenes[1].boxes)
            # Scene 2's detections carry polygons: its objects are their triangles, with fewer
            # key-points than the same image posted with the boxes (and the same bounding boxes).
            outlined = db.get_frame(rows[2]["frame_id"]).objects
            boxes = db.add_frame(encode_png(scenes[2].image), robot_id="r1", map_id="boxes",
                                 regions=[{"bbox": b} for b in scenes[2].boxes]).objects
            assert [o.bbox for o in outlined] == [o.bbox for o in boxes]
            assert all(t.num_keypoints < o.num_keypoints for t, o in zip(outlined, boxes))
        assert main([str(folder / "rgb"), "--robot-id", "r", "--regions", str(folder / "groundtruth.txt")]) == 2
        assert "not a COCO-style regions file" in capsys.readouterr().err
    finally:
        srv.stop()
