"""Bulk ingest of a recorded image sequence into aircode-db, with poses from a TUM trajectory.

    aircode-ingest rgb/ --poses groundtruth.txt --robot-id r1 --map-id office --every 30
    python -m aircode_client.ingest frames/*.jpg --robot-id r1 --url http://10.0.0.5:8000

Images are posted in file-name order, each as a frame without regions (the server describes the
whole frame for relocalization). A frame's timestamp is its file name's stem when that is a
number, as TUM RGB-D and most bag dumps name frames (``1341847980.722988.png``). ``--poses``
reads a TUM trajectory (``timestamp tx ty tz qx qy qz qw`` per line, world-from-camera, ``#``
comments) and gives each image the pose nearest in time within ``--max-dt`` seconds, as TUM's
associate.py does. ``--regions`` reads object regions from a COCO-style JSON (``images`` with
``file_name``, ``annotations`` with ``image_id`` and ``bbox`` [x, y, w, h], optional ``segmentation``,
``category_id`` named in ``categories``, ``track_id`` and ``score``), matched to the images by file
name: an image with regions is posted with them (revisit queries find its objects), one without as a
whole frame. An annotation whose ``segmentation`` is one polygon is posted as that polygon, so the
object's key-points are those inside its outline; one with several parts, a run-length mask or no
segmentation is posted as its box (``--region-shape bbox``: every annotation as its box).
``--manifest`` writes one JSON line per image: its path, timestamp, pose,
frame id and object count, or the error that refused it. A refused image does not stop the run;
the exit status is 1 when any was refused, 2 for bad arguments.

Needs only the SDK's own dependencies (tqdm for the progress bar when it is installed).
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import json
import math
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from aircode_client.client import Client
from aircode_client.errors import AirCodeAPIError, AirCodeConnectionError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class TimedPose:
    timestamp: float
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # qx, qy, qz, qw

    def as_dict(self) -> dict:
        return {"position": list(self.position), "orientation": list(self.orientation)}


def read_tum_trajectory(path: str | Path) -> list[TimedPose]:
    """A TUM trajectory file -> its poses sorted by time. Raises ValueError naming the bad line."""
    poses = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.replace(",", " ").split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw', got {len(fields)} fields")
        try:
            t, x, y, z, qx, qy, qz, qw = (float(v) for v in fields)
        except ValueError:
            raise ValueError(f"{path}:{number}: not a number in {text!r}") from None
        poses.append(TimedPose(t, (x, y, z), (qx, qy, qz, qw)))
    poses.sort(key=lambda p: p.timestamp)
    return poses


REGION_SHAPES = ("auto", "bbox")


def coco_polygon(segmentation: object, n: int) -> list[list[float]] | None:
    """A COCO ``segmentation`` -> the wire region's polygon ([[x, y], ...]) when it is one polygon
    (a list holding one flat ``[x1, y1, x2, y2, ...]``); None for several parts, a run-length mask or
    none, which are posted as their box. Raises ValueError for a malformed polygon."""
    if not isinstance(segmentation, list) or len(segmentation) != 1 or not isinstance(segmentation[0], list):
        return None
    flat = [float(v) for v in segmentation[0]]
    if len(flat) % 2 or len(flat) < 6 or not all(math.isfinite(v) for v in flat):
        raise ValueError(f"annotation {n}: a segmentation polygon needs at least 3 finite [x, y] vertices, got {len(flat)} numbers")
    return [flat[i : i + 2] for i in range(0, len(flat), 2)]


def read_coco_regions(path: str | Path, min_score: float = 0.0, shape: str = "auto") -> dict[str, list[dict]]:
    """A COCO-style JSON -> {image file name (no folders): [wire regions]}. Detections below
    ``min_score`` are left out. ``shape`` "auto": an annotation with a one-polygon segmentation
    becomes a polygon region, any other a box; "bbox": every one a box. Raises ValueError naming
    what is wrong."""
    if shape not in REGION_SHAPES:
        raise ValueError(f"region shape must be one of {REGION_SHAPES}, got {shape!r}")
    try:
        doc = json.loads(Path(path).read_text())
        names = {int(img["id"]): Path(str(img["file_name"])).name for img in doc["images"]}
        labels = {int(c["id"]): str(c["name"]) for c in doc.get("categories", [])}
        regions: dict[str, list[dict]] = {}
        for n, ann in enumerate(doc.get("annotations", [])):
            x, y, w, h = (float(v) for v in ann["bbox"])
            if w <= 0 or h <= 0:
                raise ValueError(f"annotation {n} has an empty bbox {ann['bbox']}")
            if float(ann.get("score", 1.0)) < min_score:
                continue
            polygon = coco_polygon(ann.get("segmentation"), n) if shape == "auto" else None
            region: dict = {"bbox": [x, y, x + w, y + h]} if polygon is None else {"polygon": polygon}
            if ann.get("category_id") is not None:
                region["label"] = labels.get(int(ann["category_id"]), str(ann["category_id"]))
            if ann.get("track_id") is not None:
                region["track_id"] = int(ann["track_id"])
            regions.setdefault(names[int(ann["image_id"])], []).append(region)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a COCO-style regions file ({type(exc).__name__}: {exc})") from None
    return regions


def nearest_pose(poses: Sequence[TimedPose], times: Sequence[float], timestamp: float, max_dt: float) -> TimedPose | None:
    """The pose nearest ``timestamp`` (``times`` = the poses' sorted timestamps), None beyond ``max_dt``."""
    i = bisect.bisect_left(times, timestamp)
    best = min((j for j in (i - 1, i) if 0 <= j < len(poses)), key=lambda j: abs(times[j] - timestamp), default=None)
    if best is None or abs(times[best] - timestamp) > max_dt:
        return None
    return poses[best]


def stem_timestamp(path: Path) -> float | None:
    """``1341847980.722988.png`` -> 1341847980.722988; None when the stem is not a number."""
    try:
        value = float(path.stem)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def collect_images(inputs: Sequence[str]) -> list[Path]:
    """Image files named or inside the named folders (not recursive), each folder in name order."""
    found: list[Path] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            found.extend(sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES))
        elif path.is_file():
            found.append(path)
        else:
            raise FileNotFoundError(f"{item}: no such file or folder")
    return found


def _post(db: Client, item: tuple, args: argparse.Namespace) -> dict:
    """Post one image; its manifest row. A refused image is a row with ``error``; losing the
    server raises AirCodeConnectionError."""
    path, timestamp, pose, regions = item
    row = {"path": str(path), "timestamp": timestamp, "pose": pose.as_dict() if pose else None}
    if args.require_pose and pose is None:
        return {**row, "skipped": f"no pose within {args.max_dt:g} s"}
    try:
        created = db.add_frame(str(path), robot_id=args.robot_id, map_id=args.map_id, pose=row["pose"], timestamp=timestamp,
                               regions=regions)
    except AirCodeAPIError as exc:
        return {**row, "error": f"{exc.status} {exc.code}: {exc.message}"}
    except (OSError, ValueError) as exc:  # an unreadable file
        return {**row, "error": str(exc)}
    return {**row, "frame_id": created.frame_id, "objects": len(created.objects)}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aircode-ingest", description=__doc__.splitlines()[0])
    parser.add_argument("images", nargs="+", help="image files and folders of images (.jpg, .jpeg, .png)")
    parser.add_argument("--url", default=os.environ.get("AIRCODE_URL", "http://127.0.0.1:8000"),
                        help="the server (default: $AIRCODE_URL or http://127.0.0.1:8000)")
    parser.add_argument("--api-key", default=os.environ.get("AIRCODE_API_KEY"), help="a write key (default: $AIRCODE_API_KEY)")
    parser.add_argument("--robot-id", required=True)
    parser.add_argument("--map-id", default="default")
    parser.add_argument("--poses", default=None, help="TUM trajectory: 'timestamp tx ty tz qx qy qz qw' lines, world-from-camera")
    parser.add_argument("--max-dt", type=float, default=0.02, help="largest time gap between an image and its pose, s (default 0.02)")
    parser.add_argument("--require-pose", action="store_true", help="skip images without a pose within --max-dt "
                        "(default: post them without one)")
    parser.add_argument("--regions", default=None, help="object regions per image: a COCO-style JSON (images, "
                        "annotations with bbox [x, y, w, h] and optional segmentation, categories), matched by file name")
    parser.add_argument("--region-shape", choices=REGION_SHAPES, default="auto", help="auto (default): an annotation "
                        "with a one-polygon segmentation is posted as its polygon, others as their box; bbox: all as boxes")
    parser.add_argument("--min-score", type=float, default=0.0, help="leave out --regions detections scored below this")
    parser.add_argument("--every", type=int, default=1, help="post every N-th image (default 1: all)")
    parser.add_argument("--workers", type=int, default=2, help="requests in flight (default 2)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per request (default 120)")
    parser.add_argument("--manifest", default=None, help="write one JSON line per image here")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _progress(total: int, disabled: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # the SDK does not need it
        return None
    return tqdm(total=total, unit="frame", desc="ingest", disable=disabled)


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.every < 1 or args.workers < 1 or args.max_dt < 0:
        parser.error("--every and --workers must be >= 1 and --max-dt >= 0")
    try:
        images = collect_images(args.images)[:: args.every]
        poses = read_tum_trajectory(args.poses) if args.poses else []
        regions = read_coco_regions(args.regions, args.min_score, args.region_shape) if args.regions else {}
    except (OSError, ValueError) as exc:
        print(f"aircode-ingest: {exc}", file=sys.stderr)
        return 2
    if not images:
        print("aircode-ingest: no images found", file=sys.stderr)
        return 2
    times = [p.timestamp for p in poses]
    plan = []
    for path in images:
        timestamp = stem_timestamp(path)
        if args.poses and timestamp is None:
            print(f"aircode-ingest: {path}: --poses needs each image's timestamp as its file name "
                  "(e.g. 1341847980.722988.png)", file=sys.stderr)
            return 2
        pose = nearest_pose(poses, times, timestamp, args.max_dt) if args.poses else None
        plan.append((path, timestamp, pose, regions.get(path.name)))

    counts = {"posted": 0, "objects": 0, "skipped": 0, "refused": 0, "without_pose": 0}
    with contextlib.ExitStack() as stack:  # closed in reverse: the pool stops before the client closes
        db = stack.enter_context(Client(args.url, api_key=args.api_key, timeout=args.timeout))
        manifest = stack.enter_context(open(args.manifest, "w")) if args.manifest else None
        bar = _progress(len(plan), args.no_progress)
        if bar is not None:
            stack.callback(bar.close)
        pool = stack.enter_context(ThreadPoolExecutor(args.workers))
        stack.callback(pool.shutdown, wait=True, cancel_futures=True)
        futures = [pool.submit(_post, db, item, args) for item in plan]
        try:
            for future in futures:  # in file order, args.workers requests in flight
                row = future.result()
                if "frame_id" in row:
                    counts["posted"] += 1
                    counts["objects"] += row["objects"]
                    counts["without_pose"] += row["pose"] is None
                elif "skipped" in row:
                    counts["skipped"] += 1
                else:
                    counts["refused"] += 1
                    print(f"aircode-ingest: {row['path']}: {row['error']}", file=sys.stderr)
                if manifest:
                    manifest.write(json.dumps(row) + "\n")
                if bar is not None:
                    bar.update(1)
        except AirCodeConnectionError as exc:  # the server is gone: stop, and say how far it got
            print(f"aircode-ingest: {exc}; stopped after {counts['posted']} frames", file=sys.stderr)
            return 1
    print(json.dumps({"images": len(plan), **counts, "robot_id": args.robot_id, "map_id": args.map_id}))
    return 1 if counts["refused"] else 0


if __name__ == "__main__":
    sys.exit(main())
