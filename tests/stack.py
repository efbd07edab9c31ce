"""A real deployment for the service tests: a redis-server process, `bullettime serve --workers 0` (uvicorn)
and `bullettime worker` processes, all as subprocesses talking over TCP, with keys made by the CLI."""
from __future__ import annotations

import contextlib
import json
import os
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import imageio_ffmpeg

from worker.connection import EmbeddedRedis, connect, free_port

ROOT = Path(__file__).resolve().parents[1]
# a dead worker's job lapses in seconds, not RQ's default minute and a half: heartbeats every 2 s, kept 10 s
# more, looked for every 2 s (the tests that kill a worker wait on this, not on a wall-clock guess)
QUICK_LAPSE = {"BULLETTIME_MONITOR_INTERVAL_S": "2", "BULLETTIME_HEARTBEAT_GRACE_S": "10",
               "BULLETTIME_MAINTENANCE_INTERVAL_S": "2"}
LAPSE_S = sum(map(int, QUICK_LAPSE.values()))


class Stack:
    def __init__(self, root: Path, api_fds: int | None = None, **env: str):
        """`api_fds`: the API process's file-descriptor limit (soft and hard), as a small server has."""
        self.root = root
        self.redis = EmbeddedRedis(root / "redis")
        self.conn = connect(self.redis.url)
        self.storage = root / "storage"
        self.env = os.environ | {"REDIS_URL": self.redis.url, "BULLETTIME_STORAGE": str(self.storage)} | env
        self.env.pop("BULLETTIME_DEVICE", None)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.workers: list[subprocess.Popen] = []
        self.api = self._spawn("api", ["serve", "--port", str(self.port), "--workers", "0"],
                               preexec=(lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (api_fds, api_fds)))
                               if api_fds else None)
        try:
            self._wait_ready()
        except BaseException:
            self.close()
            raise

    def _spawn(self, name: str, args: list[str], preexec=None, **env: str) -> subprocess.Popen:
        with open(self.root / f"{name}.log", "ab") as log:
            return subprocess.Popen([sys.executable, "-m", "bullettime.cli", *args], env=self.env | env, cwd=ROOT,
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=preexec)

    def _wait_ready(self, timeout: float = 600) -> None:  # a backstop for a hang: a dead API fails at once
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.api.poll() is None, f"the API exited: {self.log('api')}"
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            time.sleep(0.2)
        raise AssertionError(f"the API was not ready in {timeout} s: {self.log('api')}")

    def log(self, name: str) -> str:
        p = self.root / f"{name}.log"
        return p.read_text(errors="replace")[-4000:] if p.exists() else ""

    def start_worker(self, queues: str = "cpu,gpu", **env: str) -> subprocess.Popen:
        w = self._spawn(f"worker-{len(self.workers)}", ["worker", "--queues", queues], **env)
        self.workers.append(w)
        return w

    def create_key(self, name: str, tenant: str | None = None) -> tuple[str, str]:
        """(API key, the tenant's webhook secret) from the real `bullettime keys create`."""
        args = [sys.executable, "-m", "bullettime.cli", "keys", "create", name] + (["--tenant", tenant] if tenant else [])
        out = subprocess.run(args, env=self.env, cwd=ROOT, capture_output=True, text=True, check=True).stdout
        lines = out.splitlines()
        return lines[1].strip(), lines[2].rsplit(" ", 1)[1]

    def client(self, key: str | None) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"X-API-Key": key} if key else {}, timeout=60)

    def close(self) -> None:
        for p in [*self.workers, self.api]:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        self.conn.close()
        self.redis.stop()


def upload(client: httpx.Client, path: Path, **params) -> httpx.Response:
    with open(path, "rb") as f:
        return client.post("/v1/scenes", params=params, content=f, headers={"Content-Type": "video/mp4"})


def wait_for(client: httpx.Client, url: str, states: set[str], timeout: float, stack: Stack | None = None) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rec = client.get(url).json()
        if rec["state"] in states:
            return rec
        time.sleep(0.25)
    logs = "\n".join(stack.log(f"worker-{i}") for i in range(len(stack.workers))) if stack else ""
    raise AssertionError(f"{url} stayed {rec['state']} ({rec.get('progress')}, {rec.get('error')}) for "
                         f"{timeout} s\n{logs}")


def probe_video(path: Path) -> dict:
    """Codec, size and decoded frame count of a video, from ffmpeg itself."""
    p = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path), "-map", "0:v:0",
                        "-f", "null", "-"], capture_output=True, text=True, check=False)
    m = re.search(r"Video: (\w+).*?, (\d+)x(\d+)", p.stderr)
    frames = re.findall(r"frame=\s*(\d+)", p.stderr)
    assert m and p.returncode == 0, p.stderr[-2000:]
    return {"codec": m.group(1), "width": int(m.group(2)), "height": int(m.group(3)),
            "frames": int(frames[-1]) if frames else 0, "pix_fmt": "yuv420p" if "yuv420p" in p.stderr else "?"}


def write_static_clip(path: Path, frames: int = 12) -> Path:
    """A real, readable H.264 clip filmed by a camera that never moves (prepare must refuse it)."""
    import numpy as np

    img = (np.random.default_rng(0).random((90, 160, 3)) * 255).astype(np.uint8)
    w = imageio_ffmpeg.write_frames(str(path), (160, 90), fps=10, codec="libx264", pix_fmt_out="yuv420p",
                                    macro_block_size=1)
    w.send(None)
    for _ in range(frames):
        w.send(img.tobytes())
    w.close()
    return path


def moment_times(frame_times: list[float]) -> list[float]:
    """The times a scene's frozen moments are baked at: its frames' and BETWEEN evenly spaced between each two."""
    from nsff_core.moment import BETWEEN

    between = [a + k / (BETWEEN + 1) * (b - a) for a, b in zip(frame_times, frame_times[1:])
               for k in range(1, BETWEEN + 1)]
    return sorted(frame_times + between)


class Receiver:
    """A webhook endpoint on 127.0.0.1: each delivery's (headers, body) in `calls` and when it arrived in `times`;
    answers 200, or 500 to the first delivery when `fail_first` (to be retried)."""

    def __init__(self, fail_first: bool = False):
        self.calls: list = []  # (headers, body)
        self.times: list[float] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.times.append(time.time())
                outer.calls.append((self.headers, body))  # case-insensitive lookup
                self.send_response(500 if fail_first and len(outer.calls) == 1 else 200)
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def events(self) -> list[str]:
        return [json.loads(b)["event"] for _, b in self.calls]
