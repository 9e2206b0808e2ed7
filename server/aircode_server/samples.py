"""Rendered sample frames for the demo and the tests: textured objects on a plain floor.

Rendering (instead of shipping photos) keeps the package small and the licences simple;
each object is a distinct patch of shapes and strokes, so SIFT finds plenty of key-points.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class SampleFrame:
    image: np.ndarray                      # H x W x 3 RGB uint8
    boxes: list[list[float]]               # [x0, y0, x1, y1] per object
    labels: list[str]
    pose: dict                             # world-from-camera pose


def _shapes(rng, patch, size, kinds, count):
    for _ in range(count):
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        kind = kinds[int(rng.integers(0, len(kinds)))]
        p = tuple(int(v) for v in rng.integers(0, size, 2))
        q = tuple(int(v) for v in rng.integers(0, size, 2))
        if kind == "circle":
            cv2.circle(patch, p, int(rng.integers(4, size // 5)), color, -1)
        elif kind == "rect":
            cv2.rectangle(patch, p, q, color, -1)
        elif kind == "line":
            cv2.line(patch, p, q, color, int(rng.integers(1, 5)))
        elif kind == "text":
            text = "".join(chr(int(c)) for c in rng.integers(65, 90, 3))
            cv2.putText(patch, text, p, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.2)), color, 2)
        elif kind == "poly":
            pts = rng.integers(0, size, (int(rng.integers(3, 6)), 2)).astype(np.int32)
            cv2.fillPoly(patch, [pts], color)


def _object_patch(rng: np.random.Generator, size: int, style: int) -> np.ndarray:
    """One object; ``style`` picks its kind of texture, like a poster differs from a crate."""
    patch = np.full((size, size, 3), rng.integers(40, 215, 3), np.uint8)
    if style == 0:  # poster: shapes and letters
        _shapes(rng, patch, size, ["circle", "rect", "line", "text"], int(rng.integers(14, 24)))
    elif style == 1:  # checkerboard crate with stickers
        cell = int(rng.integers(10, 26))
        a, b = rng.integers(0, 255, 3), rng.integers(0, 255, 3)
        yy, xx = np.mgrid[0:size, 0:size]
        board = ((yy // cell + xx // cell) % 2).astype(bool)
        patch[board], patch[~board] = a, b
        _shapes(rng, patch, size, ["circle", "text"], int(rng.integers(4, 8)))
    elif style == 2:  # sign: lines of text
        for row in range(int(rng.integers(4, 7))):
            y = int((row + 1) * size / 7)
            text = "".join(chr(int(c)) for c in rng.integers(65, 90, int(rng.integers(3, 7))))
            color = tuple(int(c) for c in rng.integers(0, 120, 3))
            cv2.putText(patch, text, (int(rng.integers(2, 20)), y), cv2.FONT_HERSHEY_SIMPLEX, 0.7, color, 2)
    elif style == 3:  # stone / wood: smoothed noise with cracks
        noise = rng.normal(0, 1, (size // 4 + 1, size // 4 + 1, 3))
        noise = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)[:size, :size]
        patch = (patch.astype(np.float32) + 45 * noise).clip(0, 255).astype(np.uint8)
        _shapes(rng, patch, size, ["line"], int(rng.integers(6, 14)))
    else:  # panel: polygons and circles
        _shapes(rng, patch, size, ["poly", "circle"], int(rng.integers(10, 18)))
    cv2.rectangle(patch, (0, 0), (size - 1, size - 1), (20, 20, 20), 3)
    return patch


N_STYLES = 5


LABELS = ["crate", "sign", "poster", "cabinet", "box", "panel", "door", "shelf"]


def render_scene(seed: int, width: int = 640, height: int = 480, n_objects: int = 3) -> SampleFrame:
    """A frame with ``n_objects`` distinct textured objects, fully determined by ``seed``."""
    rng = np.random.default_rng(seed)
    base = rng.integers(90, 170)
    floor = np.full((height, width, 3), base, np.uint8)
    floor = cv2.GaussianBlur(
        (floor.astype(np.int16) + rng.normal(0, 6, floor.shape)).clip(0, 255).astype(np.uint8), (0, 0), 3
    )
    boxes, labels = [], []
    cols = np.linspace(20, width - 20, n_objects + 1)
    styles = rng.permutation(N_STYLES)
    for i in range(n_objects):
        size = int(rng.integers(130, 170))
        x0 = int(rng.integers(int(cols[i]), max(int(cols[i]) + 1, int(cols[i + 1]) - size)))
        y0 = int(rng.integers(30, height - size - 30))
        floor[y0 : y0 + size, x0 : x0 + size] = _object_patch(rng, size, int(styles[i % N_STYLES]))
        boxes.append([float(x0), float(y0), float(x0 + size), float(y0 + size)])
        labels.append(LABELS[int(rng.integers(0, len(LABELS)))])
    yaw = float(rng.uniform(-np.pi, np.pi))
    pose = {
        "position": [float(v) for v in rng.uniform(-10, 10, 3) * [1, 1, 0.1]],
        "orientation": [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))],
    }
    return SampleFrame(floor, boxes, labels, pose)


def changed_view(
    frame: SampleFrame, seed: int, *, strength: float = 1.0, brightness: float = 1.25
) -> SampleFrame:
    """The same scene seen again: a random homography, a brightness change and sensor noise."""
    rng = np.random.default_rng(seed)
    h, w = frame.image.shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    jitter = rng.uniform(-1, 1, (4, 2)) * np.float32([w, h]) * 0.06 * strength
    angle = np.deg2rad(rng.uniform(-8, 8) * strength)
    scale = 1.0 + rng.uniform(-0.1, 0.1) * strength
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    centre = np.float32([w / 2, h / 2])
    rot = (src - centre) @ np.float32([[c, s], [-s, c]]) + centre
    dst = (rot + jitter).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    warped = cv2.warpPerspective(frame.image, H, (w, h), borderMode=cv2.BORDER_REFLECT)
    warped = (warped.astype(np.float32) * brightness + rng.normal(0, 3, warped.shape)).clip(0, 255).astype(np.uint8)
    boxes = []
    for x0, y0, x1, y1 in frame.boxes:
        pts = np.float32([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])[None]
        q = cv2.perspectiveTransform(pts, H)[0]
        boxes.append([float(max(0, q[:, 0].min())), float(max(0, q[:, 1].min())), float(min(w, q[:, 0].max())), float(min(h, q[:, 1].max()))])
    return SampleFrame(warped, boxes, list(frame.labels), dict(frame.pose))


def encode_png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def encode_jpeg(image: np.ndarray, quality: int = 92) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def yolo_class_names(config_path) -> dict[int, str]:
    """``{class id: name}`` from the ``names:`` block of a YOLO ``config.yaml`` (either the
    ``id: name`` mapping or a ``- name`` list); {} when the file is missing or has none."""
    from pathlib import Path

    path = Path(config_path)
    if not path.is_file():
        return {}
    names: dict[int, str] = {}
    inside = False
    for raw in path.read_text(errors="replace").splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        if not raw.startswith((" ", "\t", "-")):
            inside = line.strip() == "names:"
            continue
        if not inside:
            continue
        item = line.strip()
        if item.startswith("- "):
            names[len(names)] = item[2:].strip().strip("'\"")
        elif ":" in item:
            key, value = item.split(":", 1)
            if key.strip().isdigit():
                names[int(key)] = value.strip().strip("'\"")
    return names


def load_photo_scenes(
    root, n: int, *, split: str = "val2017", objects_per_frame: int = 3, min_side: float = 64.0,
    first_files: int | None = None,
) -> list[SampleFrame]:
    """Real photos with object boxes from a YOLO-seg folder (``images/<split>/*.jpg`` +
    ``instance_segmentation/labels/<split>/*.txt``, e.g. coco128): the ``n`` first frames
    that have ``objects_per_frame`` instances with both box sides >= ``min_side`` pixels,
    keeping the largest ones. The pose is made up (seeded by the file name's position).
    ``first_files``: look only at the first that many label files (by name), e.g. the 40
    coco128 val2017 images that training holds out for validation."""
    from pathlib import Path

    root = Path(root)
    class_names = yolo_class_names(root / "instance_segmentation" / "config.yaml")
    labels = sorted((root / "instance_segmentation" / "labels" / split).glob("*.txt"))[:first_files]
    out: list[SampleFrame] = []
    for i, label_path in enumerate(labels):
        image_path = root / "images" / split / (label_path.stem + ".jpg")
        bgr = cv2.imread(str(image_path))
        if bgr is None:
            continue
        h, w = bgr.shape[:2]
        boxes = []
        for line in label_path.read_text().splitlines():
            values = line.split()
            if len(values) < 7:
                continue
            pts = np.asarray(values[1:], float).reshape(-1, 2) * [w, h]
            x0, y0 = pts.min(0)
            x1, y1 = pts.max(0)
            if x1 - x0 >= min_side and y1 - y0 >= min_side:
                try:
                    name = class_names.get(int(float(values[0])), "object")
                except ValueError:
                    name = "object"
                boxes.append(([float(x0), float(y0), float(x1), float(y1)], name))
        if len(boxes) < objects_per_frame:
            continue
        boxes.sort(key=lambda b: -(b[0][2] - b[0][0]) * (b[0][3] - b[0][1]))
        kept = sorted(boxes[:objects_per_frame], key=lambda b: b[0][0])
        boxes = [box for box, _ in kept]
        names = [name for _, name in kept]
        rng = np.random.default_rng(i)
        yaw = float(rng.uniform(-np.pi, np.pi))
        pose = {
            "position": [float(v) for v in rng.uniform(-10, 10, 3) * [1, 1, 0.1]],
            "orientation": [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))],
        }
        out.append(SampleFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), boxes, names, pose))
        if len(out) == n:
            break
    return out
