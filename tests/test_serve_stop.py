"""`bullettime serve` stopped as a studio's machine stops it: SIGTERM (`kill`, `docker stop`) and SIGINT
(Ctrl-C) must both stop its embedded Redis and local workers, so that the next `serve` on the same storage
starts. SIGTERM used to leave the redis-server running and the restart exited 2."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.stack import ROOT
from worker.connection import URL_FILE, free_port

pytestmark = pytest.mark.service


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"  # a zombie is stopped
    except FileNotFoundError:
        return False


def _workers_of(serve_pid: int) -> list[int]:
    """The local workers' pids (their own sessions, so found by the name serve gives them)."""
    found = []
    for d in Path("/proc").iterdir():
        with contextlib.suppress(OSError):
            if d.name.isdigit() and f"local-{serve_pid}-".encode() in (d / "cmdline").read_bytes():
                found.append(int(d.name))
    return found


def _serve(storage: Path, port: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "BULLETTIME_DEVICE")}
    log = open(storage.parent / "serve.log", "ab")  # noqa: SIM115 (the child keeps it)
    return subprocess.Popen([sys.executable, "-m", "bullettime.cli", "serve", "--storage", str(storage),
                             "--port", str(port), "--workers", "1", "--queues", "cpu"],
                            env=env | {"BULLETTIME_STORAGE": str(storage)}, cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT)


def _wait_ready(proc: subprocess.Popen, port: int, log: Path, workers: int) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"serve exited with {proc.returncode}: {log.read_text()[-3000:]}"
        with contextlib.suppress(httpx.TransportError):
            r = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
            if r.status_code == 200 and r.json()["checks"]["workers"] >= workers:
                return
        time.sleep(0.3)
    raise AssertionError(f"serve was not ready in 90 s: {log.read_text()[-3000:]}")


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 128 + signal.SIGTERM), (signal.SIGINT, 130)])
def test_a_signal_stops_the_embedded_redis_and_the_workers_and_serve_restarts(tmp_path, sig, code):
    storage, log = tmp_path / "storage", tmp_path / "serve.log"
    storage.mkdir()
    port = free_port()
    proc = _serve(storage, port)
    try:
        _wait_ready(proc, port, log, workers=1)
        redis_pid = int((storage / URL_FILE).read_text().split()[1])
        workers = _workers_of(proc.pid)
        assert _alive(redis_pid) and len(workers) == 1
        proc.send_signal(sig)
        assert proc.wait(60) == code, log.read_text()[-3000:]
        deadline = time.monotonic() + 10
        while (_alive(redis_pid) or any(map(_alive, workers))) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(redis_pid), f"the embedded redis-server (pid {redis_pid}) outlived serve"
        assert not any(map(_alive, workers)), "a local worker outlived serve"
        assert not (storage / URL_FILE).exists()
        assert "Traceback" not in log.read_text()
        again = _serve(storage, port)  # the same storage and port
        try:
            _wait_ready(again, port, log, workers=0)
        finally:
            again.send_signal(signal.SIGTERM)
            assert again.wait(60) == 128 + signal.SIGTERM
    finally:
        for p in (proc,):
            if p.poll() is None:
                p.kill()
