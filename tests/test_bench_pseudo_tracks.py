"""bench/pseudo_tracks.py: MOT-format tracks from a fixed-camera video by background subtraction."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from aircode_server.evaluation.datasets import load_mot

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "pseudo_tracks.py"
_spec = importlib.util.spec_from_file_location("pseudo_tracks", SCRIPT)
pseudo_tracks = importlib.util.module_from_spec(_spec)
sys.modules["pseudo_tracks"] = pseudo_tracks  # dataclasses look their module up
_spec.loader.exec_module(pseudo_tracks)

SIZE = (320, 240)  # width, height
PERSON = (20, 50)  # width, height


START = 20  # the sequence's first frame; the background model learns the frames before it, walker-free


def _walker_box(walker: tuple[int, int, int], t: int) -> tuple[int, int, int, int]:
    x0, y, step = walker
    return x0 + step * (t - START), y, PERSON[0], PERSON[1]


def _video(path: Path, frames: int, walkers: list[tuple[int, int, int]]) -> Path:
    """A folder of PNG frames (no codec noise): a still textured background; from frame START on,
    textured magenta upright rectangles walk across it. walker = (x at frame START, y, x step per frame)."""
    rng = np.random.default_rng(0)
    background = cv2.GaussianBlur(rng.integers(90, 170, (SIZE[1], SIZE[0], 3), dtype=np.uint8), (5, 5), 0)
    # Saturated colours: a uniformly darker patch would read as the background's shadow (MOG2 drops shadows).
    texture = np.dstack([rng.integers(200, 255, PERSON[::-1]), rng.integers(0, 40, PERSON[::-1]),
                         rng.integers(180, 255, PERSON[::-1])]).astype(np.uint8)
    path.mkdir(parents=True)
    for t in range(frames):
        image = background.copy()
        for walker in walkers if t >= START else []:
            x, y, w, h = _walker_box(walker, t)
            image[y:y + h, max(x, 0):min(x + w, SIZE[0])] = texture[:, max(-x, 0):w - max(x + w - SIZE[0], 0)]
        cv2.imwrite(str(path / f"{t:04d}.png"), image)
    return path


def _mjpg(path: Path, folder: Path) -> Path:
    files = sorted(folder.iterdir())
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, SIZE)
    assert writer.isOpened()
    for file in files:
        writer.write(cv2.imread(str(file)))
    writer.release()
    return path


def _run(video: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), str(video), "--out", str(out), "--start", str(START), "--frames", "40",
                           "--warmup", str(START), *extra], check=False, capture_output=True, text=True, timeout=120, cwd=ROOT)


def _walker_of(track_rows: np.ndarray, walkers: list[tuple[int, int, int]]) -> set:
    """What each box of a track shows: a walker k (centre within 8 px of its centre) or "group" (a box holding
    several walkers' centres, as two people overlapping make one blob). One answer per track = no swap."""
    found = set()
    for row in track_rows:
        t = START + int(row[0]) - 1
        centre = np.array([row[2] + row[4] / 2, row[3] + row[5] / 2])
        centres = [np.add(_walker_box(w, t)[:2], np.divide(PERSON, 2)) for w in walkers]
        inside = [k for k, c in enumerate(centres) if row[2] <= c[0] <= row[2] + row[4] and row[3] <= c[1] <= row[3] + row[5]]
        near = [k for k, c in enumerate(centres) if np.abs(centre - c).max() <= 8]
        assert len(near) == 1 or len(inside) >= 2, (row, near, inside)
        found.add(near[0] if len(near) == 1 and len(inside) < 2 else "group")
    return found


def test_two_walkers_apart_are_two_whole_tracks_the_eval_reads(tmp_path):
    walkers = [(10, 40, 3), (290, 150, -3)]
    video = _video(tmp_path / "apart", START + 40, walkers)
    proc = _run(video, tmp_path / "seqs")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.splitlines()[0])
    assert summary["tracks"] == 2 and summary["frames"] == 40
    rows = np.loadtxt(tmp_path / "seqs" / "apart" / "gt" / "gt.txt", delimiter=",")
    assert {frozenset(_walker_of(rows[rows[:, 1] == track], walkers)) for track in (1, 2)} == {frozenset({0}), frozenset({1})}
    for track in (1, 2):
        mine = rows[rows[:, 1] == track]
        assert len(mine) >= 38  # all but a frame at the border
        assert np.all(np.abs(mine[:, 4] - PERSON[0]) <= 2) and np.all(np.abs(mine[:, 5] - PERSON[1]) <= 2)
    dataset = load_mot(tmp_path / "seqs")
    assert len(dataset.sequences) == 1 and len(dataset.sequences[0].frames) == 40
    # The same frames as a video file: read through OpenCV's decoder, the two walkers are found again.
    proc = _run(_mjpg(tmp_path / "apart.avi", video), tmp_path / "from_video", "--min-length", "5")
    assert proc.returncode == 0, proc.stderr
    rows = np.loadtxt(tmp_path / "from_video" / "apart" / "gt" / "gt.txt", delimiter=",")
    assert set().union(*(_walker_of(rows[rows[:, 1] == track], walkers) for track in np.unique(rows[:, 1]))) == {0, 1}


def test_walkers_that_meet_end_their_tracks_instead_of_swapping(tmp_path):
    # Same row, opposite ways: they overlap in frames START + 27 to START + 33.
    walkers = [(70, 100, 3), (250, 100, -3)]
    video = _video(tmp_path / "meet", START + 40, walkers)
    proc = _run(video, tmp_path / "seqs", "--min-length", "5")
    assert proc.returncode == 0, proc.stderr
    rows = np.loadtxt(tmp_path / "seqs" / "meet" / "gt" / "gt.txt", delimiter=",")
    shows = [_walker_of(rows[rows[:, 1] == track], walkers) for track in np.unique(rows[:, 1])]
    assert all(len(s) == 1 for s in shows), shows
    # Each walker before the meeting, their blob while they overlap, each walker after it: five tracks, no swap.
    assert [next(iter(s)) for s in shows] == [0, 1, "group", 1, 0]


def test_link_tracks_needs_a_one_to_one_overlap():
    conf = dict(pseudo_tracks.DEFAULTS, min_length=1)
    a, b = (10, 10, 20, 50), (12, 10, 20, 50)
    assert [len(t.boxes) for t in pseudo_tracks.link_tracks([([a], [a]), ([b], [b])], conf)] == [2]
    # A second blob touching the box in the next frame (a split): the track ends, two new ones start.
    split = (25, 10, 20, 50)
    tracks = pseudo_tracks.link_tracks([([a], [a]), ([b, split], [b, split])], conf)
    assert sorted(len(t.boxes) for t in tracks) == [1, 1, 1]
    # A box that grew more than --max-area-change is another object.
    grown = (10, 10, 40, 60)
    assert len(pseudo_tracks.link_tracks([([a], [a]), ([grown], [grown])], conf)) == 2


def test_bad_arguments_and_an_unreadable_video_exit_with_a_message(tmp_path):
    bad = tmp_path / "not_a_video.avi"
    bad.write_bytes(b"nothing here")
    proc = _run(bad, tmp_path / "seqs")
    assert proc.returncode == 2 and ("cannot open video" in proc.stderr or "fewer than --min-length" in proc.stderr), proc.stderr
    proc = subprocess.run([sys.executable, str(SCRIPT), str(bad), "--out", str(tmp_path), "--frames", "5"],
                          check=False, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "--frames must be at least --min-length" in proc.stderr


@pytest.mark.parametrize("box, expected", [((5, 5, 20, 50), True), ((0, 5, 20, 50), False), ((5, 5, 50, 20), False)])
def test_foreground_blobs_keeps_person_shaped_blobs_off_the_border(box, expected):
    mask = np.zeros((120, 160), np.uint8)
    x, y, w, h = box
    mask[y:y + h, x:x + w] = 255
    clean, every = pseudo_tracks.foreground_blobs(mask, pseudo_tracks.DEFAULTS)
    assert every == [box] and (clean == [box]) is expected
