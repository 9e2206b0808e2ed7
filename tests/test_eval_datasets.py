"""Dataset readers on small files written here, and on the real shared data when present."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from aircode_server.evaluation.datasets import (
    DatasetError,
    detect_kind,
    landmark_of,
    load_kitti_tracking,
    load_mot_sequence,
    load_otb,
    load_sequence,
    load_view_groups,
    read_kitti_tracking_labels,
    read_mot_gt,
    read_otb_rect,
    read_view_group_manifests,
    read_view_groups,
    resolve_dataset,
)
from aircode_server.evaluation.protocol import select_frames

SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared datasets not present")


def _write_images(folder: Path, names: list[str], size=(64, 48)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        Image.new("RGB", size, (90, 90, 90)).save(folder / n)


# ---------------------------------------------------------------- MOT


def test_read_mot_gt_clips_and_drops_invalid(tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text(
        "1,1,10,10,20,30,-1\n"  # kept as is
        "1,2,-5,40,20,30,-1\n"  # clipped on the left and bottom
        "2,1,12,11,20,30,1,1,1\n"  # MOT16 row with flag 1: kept
        "2,3,5,5,10,10,0,1,1\n"  # MOT16 flag 0 = ignore
        "2,4,5,5,0,10,-1\n"  # zero width
        "3,5,100,100,10,10,-1\n"  # fully outside a 64x48 image
        "\n"
    )
    rows = read_mot_gt(gt, width=64, height=48)
    assert sorted(rows) == [0, 1]
    assert rows[0] == [(1, (10.0, 10.0, 30.0, 40.0)), (2, (0.0, 40.0, 15.0, 48.0))]
    assert rows[1] == [(1, (12.0, 11.0, 32.0, 41.0))]


def test_read_mot_gt_rejects_short_rows(tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text("1,2,3\n")
    with pytest.raises(DatasetError, match="gt.txt:1"):
        read_mot_gt(gt, 64, 48)


def test_load_mot_sequence_maps_frames_to_images(tmp_path):
    seq = tmp_path / "Seq-1"
    _write_images(seq / "img1", ["000001.jpg", "000002.jpg", "000003.jpg"])
    (seq / "gt").mkdir()
    (seq / "gt" / "gt.txt").write_text("1,7,1,1,10,10,-1\n3,7,2,2,10,10,-1\n3,8,20,20,10,10,-1\n")
    s = load_mot_sequence(seq)
    assert s.num_frames == 3
    assert sorted(s.frames) == [0, 2]
    assert s.frames[2][1].image_path.name == "000003.jpg"
    assert s.identities == {"Seq-1/7", "Seq-1/8"}
    assert detect_kind(tmp_path) == "mot"


# ---------------------------------------------------------------- OTB


@pytest.mark.parametrize("sep", [",", "\t", " "])
def test_read_otb_rect_separators(tmp_path, sep):
    f = tmp_path / "groundtruth_rect.txt"
    f.write_text(sep.join(["1", "2", "30", "40"]) + "\n" + sep.join(["3", "4", "5", "6"]) + "\n")
    np.testing.assert_allclose(read_otb_rect(f), [[1, 2, 30, 40], [3, 4, 5, 6]])


def test_load_otb_pools_sequences_as_negatives(tmp_path):
    for name, rects in [("Car", "1,1,20,20\n0,0,0,0\n2,2,20,20\n"), ("Boy", "5 5 10 10\n5 5 10 10\nNaN,NaN,NaN,NaN\n")]:
        _write_images(tmp_path / name / "img", ["0001.jpg", "0002.jpg", "0003.jpg"])
        (tmp_path / name / "groundtruth_rect.txt").write_text(rects)
    ds = load_otb(tmp_path)
    assert len(ds.sequences) == 1  # pooled
    frames = ds.sequences[0].frames
    assert {o.identity for o in frames[0]} == {"Car/0", "Boy/0"}
    assert [o.identity for o in frames[1]] == ["Boy/0"]  # Car's zero box = target absent
    assert [o.identity for o in frames[2]] == ["Car/0"]  # Boy's NaN row = target absent
    assert frames[0][0].image_path.parent.name == "img"
    assert detect_kind(tmp_path) == "otb"


# ---------------------------------------------------------------- KITTI


KITTI_LINES = (
    "0 0 Car 0 0 -1.79 296.74 161.75 455.23 292.5 2.0 1.8 4.3 -4.5 1.6 13.4 -2.1\n"
    "0 -1 DontCare -1 -1 -10 500 150 520 170 -1 -1 -1 -1000 -1000 -1000 -10\n"
    "0 1 Pedestrian 0 0 0.1 -10 100 50 200 1.7 0.6 0.8 1 1 10 0\n"
    "2 0 Car 0 1 -1.7 300 160 460 295 2.0 1.8 4.3 -4.4 1.6 13.0 -2.1\n"
)


def test_read_kitti_tracking_labels(tmp_path):
    f = tmp_path / "0000.txt"
    f.write_text(KITTI_LINES)
    rows = read_kitti_tracking_labels(f, width=400, height=300)
    assert sorted(rows) == [0, 2]
    assert rows[0][0] == (0, "Car", (296.74, 161.75, 400.0, 292.5))  # clipped to the width
    assert rows[0][1] == (1, "Pedestrian", (0.0, 100.0, 50.0, 200.0))
    assert len(rows[0]) == 2  # DontCare dropped
    cars = read_kitti_tracking_labels(f, types={"Car"})
    assert [r[1] for r in cars[0]] == ["Car"]


def test_load_kitti_tracking_layout(tmp_path):
    root = tmp_path / "training"
    (root / "label_02").mkdir(parents=True)
    (root / "label_02" / "0000.txt").write_text(KITTI_LINES)
    _write_images(root / "image_02" / "0000", ["000000.png", "000001.png", "000002.png"], size=(400, 300))
    ds = load_kitti_tracking(tmp_path)  # the parent of training/ works too
    seq = ds.sequences[0]
    assert seq.num_frames == 3
    assert seq.identities == {"0000/0", "0000/1"}
    assert seq.frames[2][0].image_path.name == "000002.png"
    assert detect_kind(tmp_path) == "kitti"


def test_kitti_missing_images_is_an_error(tmp_path):
    (tmp_path / "label_02").mkdir()
    (tmp_path / "image_02").mkdir()
    (tmp_path / "label_02" / "0003.txt").write_text(KITTI_LINES)
    with pytest.raises(DatasetError, match="no image folder"):
        load_kitti_tracking(tmp_path)


# ---------------------------------------------------------------- frame selection


def _seq_with(n_frames: int):
    from aircode_server.evaluation.datasets import MatchingSequence, ObjectAnnotation

    frames = {t: [ObjectAnnotation(Path(f"{t}.jpg"), "s/1", (0, 0, 10, 10))] for t in range(n_frames)}
    return MatchingSequence("s", n_frames, frames)


def test_select_frames_all_when_unbounded():
    frames, anchors = select_frames(_seq_with(12), [1, 10], None, None, seed=0)
    assert frames == list(range(12))
    assert anchors[1] == list(range(11)) and anchors[10] == [0, 1]


def test_select_frames_window_and_pair_cap():
    frames, anchors = select_frames(_seq_with(100), [1, 3, 5], max_frames=20, max_pairs=None, seed=4)
    assert len(frames) <= 20 and frames == list(range(frames[0], frames[0] + len(frames)))
    assert len(anchors[1]) == 19 and len(anchors[5]) == 15
    again = select_frames(_seq_with(100), [1, 3, 5], max_frames=20, max_pairs=None, seed=4)
    assert again[0] == frames  # seeded
    _, capped = select_frames(_seq_with(100), [1, 3], max_frames=20, max_pairs=4, seed=0)
    assert all(len(a) == 4 for a in capped.values())


# ---------------------------------------------------------------- real shared data


@needs_shared
def test_real_tud_campus_71_frames_8_identities():
    s = load_mot_sequence(SHARED / "mot_tud_pets" / "data" / "TUD-Campus")
    assert s.num_frames == 71
    assert len(s.frames) == 71
    assert len(s.identities) == 8
    assert sum(len(v) for v in s.frames.values()) == 359
    for objs in s.frames.values():
        for o in objs:
            x0, y0, x1, y1 = o.bbox
            assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480


@needs_shared
def test_real_named_datasets():
    mot = resolve_dataset("mot", SHARED)
    assert {s.name for s in mot.sequences} == {"TUD-Campus", "S3-MF1"}
    davis = resolve_dataset("davis", SHARED)
    assert len(davis.sequences) == 1 and len(davis.sequences[0].identities) == 12
    assert all(o.mask_path is not None for o in davis.sequences[0].frames[0])
    scannet = resolve_dataset("scannet", SHARED)
    assert len(scannet.queries) == 15 and scannet.positives[3] == {3}
    photo = resolve_dataset("phototourism", SHARED)
    assert len(photo.database) == 13 and photo.exclude_self
    assert {landmark_of(p) for p in photo.database} == {
        "london_bridge", "piazza_san_marco", "st_pauls_cathedral", "united_states_capitol"
    }
    assert all(i not in pos and pos for i, pos in enumerate(photo.positives))


def test_load_sequence_reads_pgm_frames(tmp_path):
    """Grey PGM frames (robotics and camera sequences, e.g. ViSP's) are frames like any JPEG."""
    (tmp_path / "seq").mkdir()
    for i in range(3):
        Image.new("L", (64, 48), 40 * i).save(tmp_path / "seq" / f"image.{i:04d}.pgm")
    (tmp_path / "seq" / "depth.bin").write_bytes(b"\0")  # not an image: skipped
    _write_images(tmp_path / "other", ["a.jpg"])
    ds = load_sequence(tmp_path / "seq", [tmp_path / "other" / "a.jpg"], max_gap=1)
    assert [p.name for p in ds.queries] == ["image.0000.pgm", "image.0001.pgm", "image.0002.pgm"]


def test_load_sequence_gap_bands_and_distractors(tmp_path):
    names = [f"{t}.png" for t in ("10.5", "11.5", "12.5", "13.5", "14.5")]
    _write_images(tmp_path / "seq", names)
    _write_images(tmp_path / "other", ["a.jpg", "b.jpg"])
    frames = [tmp_path / "seq" / n for n in names]
    others = [tmp_path / "other" / n for n in ("a.jpg", "b.jpg")]
    ds = load_sequence(tmp_path / "seq", others, max_gap=2)
    assert ds.database == [*frames, *others] and ds.queries == frames and ds.exclude_self
    assert ds.positives[0] == {1, 2} and ds.positives[2] == {0, 1, 3, 4}
    assert ds.ignore[0] == {3, 4} and ds.ignore[2] == set()  # farther frames: never ranked
    band = load_sequence(tmp_path / "seq", others, min_gap=2, max_gap=3)
    assert band.positives[0] == {2, 3} and band.ignore[0] == {1, 4}  # nearer frames ignored too
    assert all(i not in band.ignore[i] | band.positives[i] for i in range(5))
    assert len(load_sequence(tmp_path / "seq", others, max_frames=3).queries) == 3
    strided = load_sequence(tmp_path / "seq", others, stride=2, max_gap=1)  # frames 0, 2, 4; gaps count those kept
    assert strided.queries == frames[::2] and strided.positives[0] == {1} and strided.ignore[0] == {2}
    assert load_sequence(tmp_path / "seq", others, stride=2, max_frames=2).queries == [frames[0], frames[2]]
    with pytest.raises(DatasetError, match="stride"):
        load_sequence(tmp_path / "seq", others, stride=0)
    with pytest.raises(DatasetError, match="min_gap <= max_gap"):
        load_sequence(tmp_path / "seq", others, min_gap=3, max_gap=2)
    with pytest.raises(DatasetError, match="distractors"):
        load_sequence(tmp_path / "seq", [])
    with pytest.raises(DatasetError, match="frames of the sequence"):
        load_sequence(tmp_path / "seq", [frames[0]])


def test_view_groups_manifest_positives_and_negatives(tmp_path):
    _write_images(tmp_path / "img", ["a1.png", "a2.png", "b1.png", "b2.png", "b3.png", "n1.jpg", "n2.jpg"])
    manifest = tmp_path / "views.txt"
    manifest.write_text("# a comment line\n\nwall a1.png a2.png  # two views of a wall\n"
                        "desk b1.png b2.png b3.png\nnegatives n1.jpg n2.jpg\n")
    groups, negatives = read_view_groups(manifest, tmp_path / "img")
    assert list(groups) == ["wall", "desk"] and [p.name for p in groups["desk"]] == ["b1.png", "b2.png", "b3.png"]
    assert [p.name for p in negatives] == ["n1.jpg", "n2.jpg"]
    _write_images(tmp_path / "other", ["x.jpg"])
    ds = load_view_groups(groups, [*negatives, tmp_path / "other" / "x.jpg"], name="views")
    views = [*groups["wall"], *groups["desk"]]
    assert ds.queries == views and ds.database == [*views, *negatives, tmp_path / "other" / "x.jpg"] and ds.exclude_self
    # The other views of its group, never itself, never a negative.
    assert ds.positives == [{1}, {0}, {3, 4}, {2, 4}, {2, 3}] and ds.ignore is None
    # Paths default to the manifest's folder.
    (tmp_path / "img" / "v.txt").write_text("wall a1.png a2.png\n")
    assert [p.parent for p in read_view_groups(tmp_path / "img" / "v.txt")[0]["wall"]] == [tmp_path / "img"] * 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("wall a1.png\n", "needs at least two images"),
        ("wall a1.png missing.png\n", "missing.png does not exist"),
        ("wall a1.png a2.png\nwall b1.png b2.png\n", "listed twice"),
        ("wall a1.png a2.png\ndesk a2.png b1.png\n", "already in 'wall'"),
        ("wall a1.png a2.png\nnegatives a1.png\n", "already in 'wall'"),
        ("negatives a1.png\n# no group\n", "no view group"),
    ],
)
def test_view_groups_manifest_errors_name_the_line(tmp_path, text, message):
    _write_images(tmp_path, ["a1.png", "a2.png", "b1.png", "b2.png"])
    manifest = tmp_path / "views.txt"
    manifest.write_text(text)
    with pytest.raises(DatasetError, match=message):
        read_view_groups(manifest)


def test_view_groups_need_negatives_and_no_view_as_distractor(tmp_path):
    _write_images(tmp_path, ["a1.png", "a2.png"])
    groups = {"wall": [tmp_path / "a1.png", tmp_path / "a2.png"]}
    with pytest.raises(DatasetError, match="without negatives"):
        load_view_groups(groups, [])
    with pytest.raises(DatasetError, match="views of a group"):
        load_view_groups(groups, [tmp_path / "a2.png"])


def test_bench_opencv_manifest_is_well_formed(tmp_path):
    """The bench's default manifest (bench/opencv_views.txt) parses into its 8 pairs and 15 negatives,
    read against stand-in files of its names (the images themselves are not in CI)."""
    manifest = Path(__file__).resolve().parents[1] / "bench" / "opencv_views.txt"
    for line in manifest.read_text().splitlines():
        for name in line.split("#", 1)[0].split()[1:]:
            (tmp_path / name).touch()
    groups, negatives = read_view_groups(manifest, tmp_path)
    assert len(groups) == 8 and all(len(v) == 2 for v in groups.values()) and len(negatives) == 15
    assert {"graf", "leuven", "aero", "box"} <= set(groups)


def test_unknown_layout_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="kind:path"):
        resolve_dataset(str(tmp_path), tmp_path)


def test_bench_vismatch_manifest_is_well_formed(tmp_path):
    """bench/vismatch_views.txt parses into its 4 wide-baseline pairs and 3 negatives, read against stand-in
    files of its paths, and beside bench/opencv_views.txt without a name or image in both."""
    bench = Path(__file__).resolve().parents[1] / "bench"
    roots = {}
    for manifest in (bench / "opencv_views.txt", bench / "vismatch_views.txt"):
        roots[manifest] = tmp_path / manifest.stem
        for line in manifest.read_text().splitlines():
            for name in line.split("#", 1)[0].split()[1:]:
                (roots[manifest] / name).parent.mkdir(parents=True, exist_ok=True)
                (roots[manifest] / name).touch()
    groups, negatives = read_view_groups(bench / "vismatch_views.txt", roots[bench / "vismatch_views.txt"])
    assert set(groups) == {"montmartre", "grandcentral", "barbershop", "creation"} and len(negatives) == 3
    both, both_negatives, source = read_view_group_manifests(list(roots.items()))
    assert len(both) == 12 and len(both_negatives) == 18
    assert source["aero"] == bench / "opencv_views.txt" and source["creation"] == bench / "vismatch_views.txt"


def test_view_group_manifests_read_as_one(tmp_path):
    _write_images(tmp_path / "a", ["a1.png", "a2.png", "n1.jpg"])
    _write_images(tmp_path / "b", ["b1.png", "b2.png", "n2.jpg"])
    first, second = tmp_path / "a.txt", tmp_path / "b.txt"
    first.write_text("wall a1.png a2.png\nnegatives n1.jpg\n")
    second.write_text("desk b1.png b2.png\nnegatives n2.jpg\n")
    groups, negatives, source = read_view_group_manifests([(first, tmp_path / "a"), (second, tmp_path / "b")])
    assert list(groups) == ["wall", "desk"] and [p.name for p in negatives] == ["n1.jpg", "n2.jpg"]
    assert source == {"wall": first, "desk": second}
    second.write_text("wall b1.png b2.png\n")
    with pytest.raises(DatasetError, match=r"'wall' is listed twice \(in .*a.txt\)"):
        read_view_group_manifests([(first, tmp_path / "a"), (second, tmp_path / "b")])
    second.write_text("desk a1.png b2.png\n")
    with pytest.raises(DatasetError, match="a1.png is already in 'wall'"):
        read_view_group_manifests([(first, tmp_path / "a"), (second, tmp_path / "a")])
    second.write_text("negatives n2.jpg\n")
    with pytest.raises(DatasetError, match="b.txt lists no view group"):
        read_view_group_manifests([(first, tmp_path / "a"), (second, tmp_path / "b")])
