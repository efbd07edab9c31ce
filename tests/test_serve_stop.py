"""`bullettime serve` stopped as a studio's machine stops it: SIGTERM (`kill`, `docker stop`) and SIGINT
(Ctrl-C) must both stop its embedded Redis and local workers, so that the next `serve` on the same storage
starts. SIGTERM used to leave the redis-server running and the restart exited 2."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.stack import QUICK_LAPSE, ROOT
from worker.connection import URL_FILE, free_port

pytestmark = pytest.mark.service


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"  # a zombie is stopped
    except FileNotFoundError:
        return False


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
    return out


def _workers_of(serve_pid: int) -> list[int]:
    """The local workers' pids: serve's children by the name it gives them (a job's work horse, a fork of its
    worker, has the same command line and the worker as its parent)."""
    return [pid for pid in _children(serve_pid)
            if f"local-{serve_pid}-".encode() in Path(f"/proc/{pid}/cmdline").read_bytes()]


def _serve(storage: Path, port: int, sigint_ignored: bool = False) -> subprocess.Popen:
    """`sigint_ignored`: started as a script's background job (`serve &`) is, SIGINT ignored from the start."""
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "BULLETTIME_DEVICE")}
    log = open(storage.parent / "serve.log", "ab")  # noqa: SIM115 (the child keeps it)
    sigint = signal.SIG_IGN if sigint_ignored else signal.SIG_DFL  # not what the suite's own shell left
    return subprocess.Popen([sys.executable, "-m", "bullettime.cli", "serve", "--storage", str(storage),
                             "--port", str(port), "--workers", "1", "--queues", "cpu,gpu"],
                            env=env | QUICK_LAPSE | {"BULLETTIME_STORAGE": str(storage)}, cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))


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


# SIGINT to a serve that inherited it ignored (a script's background job; serve exited 0 there): serve sets its
# own SIGINT handler either way, so this case takes the path of an inherited default handler too
@pytest.mark.parametrize("sig,code,ignored", [(signal.SIGTERM, 128 + signal.SIGTERM, False),
                                              (signal.SIGINT, 130, True)])
def test_a_signal_stops_the_embedded_redis_and_the_workers_and_serve_restarts(tmp_path, sig, code, ignored):
    storage, log = tmp_path / "storage", tmp_path / "serve.log"
    storage.mkdir()
    port = free_port()
    proc = _serve(storage, port, sigint_ignored=ignored)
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


def test_everything_sigkilled_mid_training_and_restarted_finishes_from_the_checkpoint(tmp_path, small_clip):
    """A training job runs; its worker is SIGKILLed, then the embedded Redis and `serve` together. `serve` is
    started again on the same storage: the scene finishes from its newest checkpoint, and its record, upload
    and prepared scene are all still there."""
    storage, log = tmp_path / "storage", tmp_path / "serve.log"
    storage.mkdir()
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "BULLETTIME_DEVICE")}
    env["BULLETTIME_STORAGE"] = str(storage)
    proc = _serve(storage, port)
    again = None
    try:
        _wait_ready(proc, port, log, workers=1)
        out = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "crash"], env=env,
                             cwd=ROOT, capture_output=True, text=True, check=True).stdout
        key = out.splitlines()[1].strip()
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"X-API-Key": key}, timeout=60) as c:
            r = c.post("/v1/scenes", content=small_clip.read_bytes(), params={
                "train_steps": 150, "config": ["train.checkpoint_every=10", "train.log_every=5"]})
            assert r.status_code == 202, r.text
            sid, before = r.json()["id"], r.json()
        run = storage / "scenes" / sid / "run"
        deadline = time.monotonic() + 240
        while not any(int(p.stem[5:]) >= 30 for p in (run / "checkpoints").glob("step_*.pt")):
            assert time.monotonic() < deadline and proc.poll() is None, log.read_text()[-3000:]
            time.sleep(0.2)
        (worker,) = _workers_of(proc.pid)
        horses = _children(worker)
        redis_pid = int((storage / URL_FILE).read_text().split()[1])
        os.kill(worker, signal.SIGKILL)
        for pid in (redis_pid, proc.pid):
            os.kill(pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(map(_alive, [redis_pid, worker, *horses])):
            assert time.monotonic() < deadline, "a process outlived its SIGKILL"
            time.sleep(0.1)
        steps_at_kill = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
        ckpt_at_kill = max(int(p.stem[5:]) for p in (run / "checkpoints").glob("step_*.pt"))

        again = _serve(storage, port)  # its stale redis.url names a dead server: it starts anyway
        _wait_ready(again, port, log, workers=1)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"X-API-Key": key}, timeout=60) as c:
            deadline = time.monotonic() + 400
            while (scene := c.get(f"/v1/scenes/{sid}").json())["state"] not in ("ready", "failed"):
                assert time.monotonic() < deadline and again.poll() is None, (scene, log.read_text()[-3000:])
                time.sleep(1)
            assert scene["state"] == "ready", scene
            assert scene["train"]["steps"] == 150
            assert scene["input"] == before["input"] and scene["created_at"] == before["created_at"]
            assert [s["id"] for s in c.get("/v1/scenes").json()["items"]] == [sid]
        steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
        assert steps[: len(steps_at_kill)] == steps_at_kill
        assert steps[len(steps_at_kill)] == ckpt_at_kill + 5 and steps[-1] == 150  # resumed, not restarted
        kept = storage / "scenes" / sid / "upload" / "clip.mp4"
        assert hashlib.sha256(kept.read_bytes()).hexdigest() == before["input"]["sha256"]
        assert (storage / "scenes" / sid / "scene" / "transforms.json").is_file()
    finally:
        for p in (proc, again):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(60)


def _link(fd: Path) -> str:
    try:
        return os.readlink(fd)
    except FileNotFoundError:  # closed between the listing and the read
        return ""


def _sockets(pid: int) -> int:
    return sum(1 for fd in Path(f"/proc/{pid}/fd").iterdir()
               if _link(fd).startswith("socket:")) if _alive(pid) else 0


def test_api_processes_share_the_port_and_stop_together(tmp_path):
    """BULLETTIME_HTTP_PROCESSES=2: two API processes accept on serve's one port (connections reach both), and
    a SIGTERM to serve stops them, and its embedded Redis, with it."""
    storage, port = tmp_path / "storage", free_port()
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"} | {
        "BULLETTIME_STORAGE": str(storage), "BULLETTIME_HTTP_PROCESSES": "2"}
    with open(tmp_path / "serve.log", "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "bullettime.cli", "serve", "--storage", str(storage),
                                 "--port", str(port), "--workers", "0"], env=env, cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        _wait_ready(proc, port, tmp_path / "serve.log", workers=0)
        api = [pid for pid in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(api) == 2, (api, (tmp_path / "serve.log").read_text()[-2000:])
        before = {pid: _sockets(pid) for pid in api}
        conns = []
        for _ in range(40):  # each answered, then held open: its socket stays in the process that accepted it
            c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10)
            assert c.get("/healthz").status_code == 200
            conns.append(c)
        held = {pid: _sockets(pid) - before[pid] for pid in api}
        assert sum(held.values()) >= 40 and all(n > 0 for n in held.values()), held
        for c in conns:
            c.close()
        redis_pid = int((storage / URL_FILE).read_text().split()[1])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 128 + signal.SIGTERM
        assert not any(_alive(pid) for pid in [*api, redis_pid])
    finally:
        if proc.poll() is None:
            proc.kill()
