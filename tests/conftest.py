"""Shared fixtures: a real uvicorn server on a loopback port, driven through the SDK."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"


@pytest.fixture(scope="session")
def rgb():
    """A real COCO frame (640 x 480 RGB uint8) for the encoder tests; skipped without the datasets."""
    import cv2

    path = SHARED / "coco128" / "images" / "train2017" / "000000000009.jpg"
    if not path.is_file():
        pytest.skip(f"dataset image {path} not available")
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``aircode-db serve`` in a child process, so restarts and kills are real."""

    def __init__(self, data_dir: Path, extra_env: dict | None = None, args: list[str] | None = None):
        self.data_dir = data_dir
        self.extra_env = extra_env or {}
        self.args = args or []
        self.port = free_port()
        self.proc: subprocess.Popen | None = None
        self.log = data_dir.parent / f"server-{self.port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 90.0) -> ServerProcess:
        env = dict(os.environ)
        env.setdefault("AIRCODE_TORCH_THREADS", "1")
        env["PYTHONPATH"] = os.pathsep.join(
            [str(ROOT / "schemas"), str(ROOT / "server"), str(ROOT / "client"), env.get("PYTHONPATH", "")]
        )
        env.update(self.extra_env)
        cmd = [sys.executable, "-m", "aircode_server.cli", "serve", "--host", "127.0.0.1",
               "--port", str(self.port), "--data-dir", str(self.data_dir), *self.args]
        self._logf = open(self.log, "ab")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._logf, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server did not become healthy:\n{self.log.read_text()[-3000:]}")

    def stop(self, kill: bool = False) -> None:
        if self.proc and self.proc.poll() is None:
            if kill:
                self.proc.kill()
            else:
                self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None
        if getattr(self, "_logf", None):
            self._logf.close()


@pytest.fixture
def server_factory(tmp_path):
    started: list[ServerProcess] = []

    def make(data_dir: Path | None = None, **kw) -> ServerProcess:
        srv = ServerProcess(data_dir or (tmp_path / "data"), **kw)
        started.append(srv)
        return srv.start()

    yield make
    for srv in started:
        srv.stop()


# ---- ops fixtures (tests/test_auth.py, test_ops.py, test_limits.py) -----------------------
SHIPPED_WEIGHTS = ROOT / "server" / "aircode_server" / "weights" / "aircode_sift.pt"


def ops_server_env(**extra: str) -> dict:
    """Environment for ops tests whose checks do not depend on descriptor quality.

    They run on the shipped weights; only while those are not in the tree yet do they fall
    back to untrained ones (identical images still give identical descriptors).
    """
    env = {} if SHIPPED_WEIGHTS.exists() else {"AIRCODE_ALLOW_UNTRAINED": "1"}
    env.update(extra)
    return env


def run_cli(*args: str, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``aircode-db ARGS`` in a child interpreter (text output captured)."""
    full_env = dict(os.environ)
    full_env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT / "schemas"), str(ROOT / "server"), str(ROOT / "client"), full_env.get("PYTHONPATH", "")]
    )
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-m", "aircode_server.cli", *args], env=full_env,
                          capture_output=True, text=True, timeout=timeout)


def camera_path(folder: Path, frames: int, *, step: int = 12, size: tuple[int, int] = (320, 240),
                image: str = "000000000025.jpg") -> list[Path]:
    """A camera panning across a real photo (a coco128 image): crops ``step`` px apart, ``size``
    (width, height), saved as grey PGM frames in name order, as a robot's logged camera path."""
    from PIL import Image

    photo = Image.open(SHARED / "coco128" / "images" / "train2017" / image).convert("L")
    folder.mkdir(parents=True)
    paths = []
    for i in range(frames):
        paths.append(folder / f"image.{i:04d}.pgm")
        photo.crop((step * i, 0, step * i + size[0], size[1])).save(paths[-1])
    return paths
