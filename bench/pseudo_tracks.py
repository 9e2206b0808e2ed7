"""A MOT-format object validation sequence from a fixed-camera video, labelled by background subtraction.

    python bench/pseudo_tracks.py VIDEO_OR_IMAGE_FOLDER --out DIR [--start 100 --frames 300]

The objects' descriptors had only homography (and bent) views of still photos to be validated on,
whose gains twice did not carry over to the real tracks of MOT and DAVIS (docs/TRAINING.md stages 34
and 35). This makes real multi-frame tracks from any video of a fixed camera, without annotation:
OpenCV's MOG2 background model marks the moving pixels; each clean blob (large enough, person-shaped,
off the border, filling its box) is an object; a blob continues a track from the previous frame only
when the link is unambiguous (each of the two overlaps the other alone, IoU >= --link-iou, area within
--max-area-change), so a merge or a split ends the tracks involved rather than swapping identities.
Tracks shorter than --min-length frames are dropped. The result is a sequence folder that
`aircode-db eval --datasets mot:DIR` reads like any MOT sequence (``img1/`` frames, ``gt/gt.txt`` rows
``frame,track,left,top,w,h,1,-1,-1,-1``), plus ``tracks.json`` with the counts and settings.

Labels are pseudo-labels: one person whose track broke at a merge becomes two identities, so a few
pairs across a break are labelled negative although they match; every method is scored on the same
labels. OpenCV's ``vtest.avi`` (Debian's opencv-doc, `bash bench/fetch_opencv_samples.sh`) is PETS
2009 footage of the campus and camera of the eval's PETS S3-MF1, another sequence with other people:
a choice made on it is made on that scene (TUD-Campus and DAVIS are independent of it).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import cv2
import numpy as np
from aircode_server.evaluation.protocol import box_iou

DEFAULTS = {
    "history": 300,  # MOG2 frames of background memory
    "var_threshold": 16.0,  # MOG2 squared Mahalanobis distance for foreground
    "warmup": 60,  # frames fed to the background model before --start (clipped at the video's start)
    "min_area": 400,  # foreground pixels of a blob
    "min_aspect": 1.2,  # box height / width: people stand
    "max_aspect": 4.5,
    "min_fill": 0.35,  # blob pixels / box pixels
    "border": 3,  # px: blobs touching the border are cut by it
    "link_iou": 0.4,
    "max_area_change": 1.4,  # box area ratio between consecutive frames, either way
    "min_length": 11,  # frames: d = 10 needs 11
}
TOUCH_IOU = 0.05  # two blobs of consecutive frames this overlapping touch: a link needs exactly one each way


@dataclass
class Track:
    track_id: int
    boxes: dict[int, tuple[int, int, int, int]] = field(default_factory=dict)  # frame index -> x, y, w, h


def _corners(boxes: list[tuple[int, int, int, int]]) -> np.ndarray:
    """x, y, w, h boxes -> (n, 4) [x0, y0, x1, y1], the layout of the eval's box_iou."""
    return np.array([[x, y, x + w, y + h] for x, y, w, h in boxes], np.float64).reshape(-1, 4)


def foreground_blobs(mask: np.ndarray, conf: dict) -> tuple[list[tuple[int, int, int, int]], list[tuple[int, int, int, int]]]:
    """(clean objects, every blob): boxes x, y, w, h of a binary foreground mask's components.

    Every blob of at least a quarter of --min-area counts for the ambiguity test, the clean ones are objects."""
    height, width = mask.shape
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    clean, every = [], []
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < conf["min_area"] / 4:
            continue
        box = (x, y, w, h)
        every.append(box)
        b = conf["border"]
        if (area >= conf["min_area"] and conf["min_aspect"] <= h / w <= conf["max_aspect"] and area / (w * h) >= conf["min_fill"]
                and x >= b and y >= b and x + w <= width - b and y + h <= height - b):
            clean.append(box)
    return clean, every


def link_tracks(frames: list[tuple[list, list]], conf: dict) -> list[Track]:
    """Tracks from per-frame (clean, every) blob lists; a link must be one-to-one among all blobs."""
    tracks: list[Track] = []
    previous_clean: list = []
    previous_every: list = []
    previous_tracks: list[Track] = []  # the track of each previous clean box
    for t, (clean, every) in enumerate(frames):
        back = box_iou(_corners(clean), _corners(previous_every)) > TOUCH_IOU  # which previous blobs each box touches
        forward = box_iou(_corners(previous_clean), _corners(every)) > TOUCH_IOU  # which blobs each previous box touches
        link = box_iou(_corners(clean), _corners(previous_clean))
        now: list[Track] = []
        for j, box in enumerate(clean):
            chosen = None
            touching = np.flatnonzero(back[j])
            if len(touching) == 1 and previous_every[touching[0]] in previous_clean:
                i = previous_clean.index(previous_every[touching[0]])
                prev = previous_clean[i]
                ratio = (box[2] * box[3]) / float(prev[2] * prev[3])
                if (forward[i].sum() == 1 and link[j, i] >= conf["link_iou"]
                        and 1 / conf["max_area_change"] <= ratio <= conf["max_area_change"]):
                    chosen = previous_tracks[i]
            if chosen is None:
                chosen = Track(track_id=len(tracks) + 1)
                tracks.append(chosen)
            chosen.boxes[t] = box
            now.append(chosen)
        previous_clean, previous_every, previous_tracks = clean, every, now
    kept = [tr for tr in tracks if len(tr.boxes) >= conf["min_length"]]
    for new_id, tr in enumerate(kept, start=1):
        tr.track_id = new_id
    return kept


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def _frames(path: Path):
    """The frames of a video file, or of a folder of images in name order (e.g. a MOT ``img1/``)."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path} holds no {'/'.join(IMAGE_SUFFIXES)} images")
        for file in files:
            image = cv2.imread(str(file), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"cannot read image {file}")
            yield image
        return
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"cannot open video {path}")
    try:
        while True:
            ok, image = capture.read()
            if not ok:
                return
            yield image
    finally:
        capture.release()


def read_video(path: Path, start: int, frames: int, warmup: int, conf: dict) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The frames start .. start + frames - 1 of a video (or image folder) and their foreground masks.

    The background model is fed the --warmup frames before start first (fewer at the video's start)."""
    model = cv2.createBackgroundSubtractorMOG2(history=conf["history"], varThreshold=conf["var_threshold"], detectShadows=True)
    opening = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    closing = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    images, masks = [], []
    first = max(0, start - warmup)
    for index, image in enumerate(_frames(path)):
        if len(images) >= frames:
            break
        if index < first:
            continue
        raw = model.apply(image)
        if index >= start:
            mask = np.where(raw == 255, 255, 0).astype(np.uint8)  # 127 = shadow
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, opening)
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, closing)
            images.append(image)
            masks.append(mask)
    return images, masks


def write_sequence(out: Path, name: str, images: list[np.ndarray], tracks: list[Track], summary: dict) -> Path:
    seq = out / name
    (seq / "img1").mkdir(parents=True, exist_ok=True)
    (seq / "gt").mkdir(parents=True, exist_ok=True)
    for t, image in enumerate(images):
        cv2.imwrite(str(seq / "img1" / f"{t + 1:06d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    rows = sorted((t + 1, tr.track_id, *box) for tr in tracks for t, box in tr.boxes.items())
    (seq / "gt" / "gt.txt").write_text("".join(f"{f},{i},{x},{y},{w},{h},1,-1,-1,-1\n" for f, i, x, y, w, h in rows))
    (seq / "tracks.json").write_text(json.dumps(summary, indent=2) + "\n")
    return seq


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("video", type=Path, help="a video file, or a folder of its frames as images (name order)")
    parser.add_argument("--out", type=Path, required=True, help="folder the sequence folder is written under")
    parser.add_argument("--name", default=None, help="sequence folder name (default: the video's stem)")
    parser.add_argument("--start", type=int, default=100, help="first frame (0-based) of the sequence")
    parser.add_argument("--frames", type=int, default=300)
    for key, value in DEFAULTS.items():
        parser.add_argument(f"--{key.replace('_', '-')}", type=type(value), default=value)
    args = parser.parse_args(argv)
    if args.frames < args.min_length:
        parser.error(f"--frames must be at least --min-length ({args.min_length}), got {args.frames}")
    conf = {key: getattr(args, key) for key in DEFAULTS}
    try:
        images, masks = read_video(args.video, args.start, args.frames, args.warmup, conf)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if len(images) < args.min_length:
        print(f"error: {args.video} has {len(images)} frames from {args.start}, fewer than --min-length", file=sys.stderr)
        return 2
    tracks = link_tracks([foreground_blobs(m, conf) for m in masks], conf)
    lengths = [len(tr.boxes) for tr in tracks]
    summary = {
        "video": str(args.video), "start": args.start, "frames": len(images), "conf": conf,
        "tracks": len(tracks), "boxes": int(sum(lengths)),
        "track_length": {"min": min(lengths, default=0), "median": float(np.median(lengths)) if lengths else 0.0,
                         "max": max(lengths, default=0)},
        "boxes_per_frame": round(sum(lengths) / len(images), 2),
    }
    seq = write_sequence(args.out, args.name or args.video.stem, images, tracks, summary)
    print(json.dumps(summary))
    print(seq)
    return 0 if tracks else 1


if __name__ == "__main__":
    raise SystemExit(main())
