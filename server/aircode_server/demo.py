"""``aircode-db demo``: the whole loop in under a minute.

Starts a real server on a free loopback port (a child process, embedded SQLite in a
temporary data directory), ingests rendered sample frames from two robots, then asks
with changed views (new viewpoint, brighter light): "seen before?" and "where am I?".
Prints the answers as tables and draws the matches side by side into a PNG.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from aircode_server.samples import changed_view, encode_jpeg, load_photo_scenes, render_scene

N_SCENES = 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(data_dir: Path, port: int, log_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "aircode_server.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--data-dir", str(data_dir)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [*sys.path, env.get("PYTHONPATH", "")] if p)
    return subprocess.Popen(cmd, stdout=open(log_path, "wb"), stderr=subprocess.STDOUT, env=env)


def _wait_healthy(db, proc: subprocess.Popen, log_path: Path, timeout: float = 120.0):
    from aircode_client import AirCodeConnectionError

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited early:\n{log_path.read_text()[-2000:]}")
        try:
            return db.health()
        except AirCodeConnectionError:
            time.sleep(0.25)
    raise RuntimeError("the server did not become healthy in time")


def draw_matches(query_img, query_boxes, stored_img, stored_boxes, pairs, scores) -> np.ndarray:
    """Query view left, stored frame right, a line and score per matched object."""
    h = max(query_img.shape[0], stored_img.shape[0])
    canvas = np.full((h, query_img.shape[1] + stored_img.shape[1] + 10, 3), 255, np.uint8)
    canvas[: query_img.shape[0], : query_img.shape[1]] = query_img
    off = query_img.shape[1] + 10
    canvas[: stored_img.shape[0], off:] = stored_img
    palette = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240)]
    for n, ((qi, si), s) in enumerate(zip(pairs, scores)):
        c = palette[n % len(palette)]
        qb = [int(v) for v in query_boxes[qi]]
        sb = [int(v) for v in stored_boxes[si]]
        cv2.rectangle(canvas, (qb[0], qb[1]), (qb[2], qb[3]), c, 3)
        cv2.rectangle(canvas, (sb[0] + off, sb[1]), (sb[2] + off, sb[3]), c, 3)
        qc = ((qb[0] + qb[2]) // 2, (qb[1] + qb[3]) // 2)
        sc = ((sb[0] + sb[2]) // 2 + off, (sb[1] + sb[3]) // 2)
        cv2.line(canvas, qc, sc, c, 2, cv2.LINE_AA)
        cv2.putText(canvas, f"{s:.3f}", (qb[0] + 4, qb[1] + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.7, c, 2, cv2.LINE_AA)
    return canvas


def _photo_root(photos: str | None) -> Path | None:
    """Where to find real photos with object boxes: --photos, else the shared datasets
    beside this checkout or the current directory (coco128 val2017, YOLO-seg labels)."""
    if photos == "none":
        return None
    candidates = [Path(photos)] if photos else [
        Path.cwd().parent / "shared" / "datasets" / "coco128",
        Path(__file__).resolve().parents[3] / "shared" / "datasets" / "coco128",
    ]
    for c in candidates:
        if (c / "instance_segmentation" / "labels" / "val2017").is_dir():
            return c
    if photos:
        raise SystemExit(f"--photos {photos}: no instance_segmentation/labels/val2017 folder there")
    return None


def run_demo(out: Path, keep: bool = False, photos: str | None = None) -> int:
    from rich.console import Console
    from rich.table import Table

    from aircode_client import Client

    console = Console(width=max(110, Console().width))
    t0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(tempfile.mkdtemp(prefix="aircode-demo-"))
    port = _free_port()
    log_path = out / "server.log"
    console.print(f"[bold]aircode-db demo[/bold]: starting a server on http://127.0.0.1:{port} (data in {data_dir})")
    proc = _start_server(data_dir, port, log_path)
    try:
        with Client(f"http://127.0.0.1:{port}", timeout=120) as db:
            health = _wait_healthy(db, proc, log_path)
            console.print(f"server ready: weights [cyan]{health.weights}[/cyan], key-points [cyan]{health.keypoints}[/cyan]")

            root = _photo_root(photos)
            scenes = load_photo_scenes(root, N_SCENES) if root else []
            if len(scenes) == N_SCENES:
                console.print(f"sample frames: {N_SCENES} photos of {root} (val2017, never used in training)")
            else:
                scenes = [render_scene(seed) for seed in range(N_SCENES)]
                console.print(f"sample frames: {N_SCENES} rendered scenes (pass --photos DIR for real photos)")
            stored = []
            for i, sc in enumerate(scenes):
                regions = [{"bbox": b, "label": l} for b, l in zip(sc.boxes, sc.labels)]
                res = db.add_frame(encode_jpeg(sc.image), robot_id=f"robot-{i % 2}", map_id="warehouse",
                                   pose=sc.pose, timestamp=time.time(), regions=regions)
                stored.append(res)
            st = db.stats()
            console.print(f"ingested {st.frames} frames with {st.objects} objects from 2 robots into map 'warehouse'")

            table = Table(title="Revisit: have I seen these objects before? (changed viewpoint + brighter light)")
            for col in ("query frame", "object", "best match", "in frame", "robot", "score", "correct"):
                table.add_column(col)
            reloc = Table(title="Relocalization: which stored frame shows what I see now?")
            for col in ("query frame", "best frame", "score", "matched objects", "pose of stored frame (x, y, z)", "correct"):
                reloc.add_column(col)
            correct = total = reloc_ok = 0
            pictures = []
            for i, sc in enumerate(scenes):
                view = changed_view(sc, seed=1000 + i)
                regions = [{"bbox": b} for b in view.boxes]
                q = db.query_objects(view.image, regions=regions, k=3, min_score=-1.0)
                for obj in q.objects:
                    best = obj.matches[0]
                    expected = stored[i].objects[obj.region_index].object_id
                    ok = best.object_id == expected
                    correct += ok
                    total += 1
                    table.add_row(f"view {i}", f"#{obj.region_index}", f"object {best.object_id} ({best.label})",
                                  str(best.frame_id), best.robot_id, f"{best.score:.3f}", "yes" if ok else "[red]no[/red]")
                r = db.relocalize(view.image, regions=regions, top_n=3)
                if r.candidates:
                    c = r.candidates[0]
                    ok = c.frame_id == stored[i].frame_id
                    reloc_ok += ok
                    pos = ", ".join(f"{v:.2f}" for v in c.pose.position) if c.pose else "-"
                    reloc.add_row(f"view {i}", str(c.frame_id), f"{c.score:.2f}", str(len(c.pairs)), pos,
                                  "yes" if ok else "[red]no[/red]")
                    if len(pictures) < 2:
                        j = [s.frame_id for s in stored].index(c.frame_id)
                        idx = {o.object_id: k for k, o in enumerate(stored[j].objects)}
                        pairs = [(p.region_index, idx[p.object_id]) for p in c.pairs]
                        pictures.append(draw_matches(view.image, view.boxes, scenes[j].image, scenes[j].boxes, pairs,
                                                     [p.score for p in c.pairs]))
                else:
                    reloc.add_row(f"view {i}", "-", "-", "0", "-", "[red]no[/red]")
            console.print(table)
            console.print(reloc)
            png = out / "matches.png"
            if pictures:
                cv2.imwrite(str(png), cv2.cvtColor(np.vstack(pictures), cv2.COLOR_RGB2BGR))
            console.print(
                f"revisit top-1: [bold]{correct}/{total}[/bold]; relocalization top-1: [bold]{reloc_ok}/{len(scenes)}[/bold]; "
                f"picture of the matches: [bold]{png}[/bold]; took {time.monotonic() - t0:.1f} s"
            )
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        if not keep:
            shutil.rmtree(data_dir, ignore_errors=True)
        else:
            console.print(f"data kept in {data_dir}")
    return 0
