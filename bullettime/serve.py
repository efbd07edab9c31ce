"""`bullettime serve`: the API with, on one machine, everything it needs: an embedded Redis when REDIS_URL is
not set, and local worker processes (restarted if they die). In production each piece runs on its own
(docker/compose.yaml): redis-server, `bullettime serve --workers 0`, and `bullettime worker` per GPU."""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from worker.connection import URL_FILE, EmbeddedRedis, running_embedded_url
from worker.settings import Settings, env_name
from worker.storage import is_object_store

log = logging.getLogger("bullettime.serve")
# a stop waits this long for open requests (a stalled upload held it 37 s), then cancels them
GRACEFUL_SHUTDOWN_S = 10


class LocalWorkers:
    """N `bullettime worker` child processes, each in its own session; a dead one is started again."""

    def __init__(self, n: int, queues: str, env: dict[str, str], log_dir: Path):
        self.n, self.queues, self.env, self.log_dir = n, queues, env, log_dir
        self.procs: list[subprocess.Popen] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._supervise, name="bullettime-workers", daemon=True)

    def _spawn(self, i: int) -> subprocess.Popen:
        with open(self.log_dir / f"worker-{i}.log", "ab") as out:  # the child keeps its own descriptor
            return subprocess.Popen([sys.executable, "-m", "bullettime.cli", "worker", "--queues", self.queues,
                                     "--name", f"local-{os.getpid()}-{i}-{int(time.time())}"],
                                    env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs = [self._spawn(i) for i in range(self.n)]
        self._thread.start()

    def _supervise(self) -> None:
        while not self._stop.wait(2.0):
            for i, p in enumerate(self.procs):
                if p.poll() is not None and not self._stop.is_set():
                    log.warning("local worker %d exited with %s; starting another", i, p.returncode)
                    self.procs[i] = self._spawn(i)

    def stop(self, grace_s: float = 15.0) -> None:
        """SIGTERM (RQ's warm shutdown; a training job checkpoints and is retried later), then force."""
        self._stop.set()
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
            alive = [p for p in self.procs if p.poll() is None]
            if not alive:
                return
            for p in alive:
                p.send_signal(sig)
            deadline = time.monotonic() + wait_s
            for p in alive:
                try:
                    p.wait(max(deadline - time.monotonic(), 0.1))
                except subprocess.TimeoutExpired:
                    pass


def _serve_http(app_settings, host: str, port: int, limits, sock=None) -> None:
    """One API process: the app and its guarded server, on `sock` when processes share a listening socket."""
    import uvicorn

    from service.app import create_app
    from service.connections import server_config

    config = server_config(create_app(app_settings), host, port, limits, app_settings.keep_alive_s,
                           GRACEFUL_SHUTDOWN_S, app_settings.trusted_proxies)
    uvicorn.Server(config).run(sockets=[sock] if sock is not None else None)


def _serve_processes(app_settings, host: str, port: int, limits, n: int) -> int:
    """n API processes accepting on one socket bound here (the kernel spreads the connections); each gets 1/n
    of the connection limits. SIGTERM or Ctrl+C stops them all (each finishes its open requests); one that
    dies stops the rest, for the deployment's supervisor to restart the whole server."""
    import multiprocessing
    import uvicorn

    sock = uvicorn.Config(None, host=host, port=port).bind_socket()
    share = limits.shared(n)
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter each: no threads or locks copied by fork
    procs = [ctx.Process(target=_serve_http, args=(app_settings, host, port, share, sock), name=f"api-{i}")
             for i in range(n)]
    for proc in procs:
        proc.start()
    try:
        while all(proc.is_alive() for proc in procs):
            time.sleep(0.5)
        dead = [f"{proc.name} (exit {proc.exitcode})" for proc in procs if not proc.is_alive()]
        log.error("API process %s exited; stopping the others", ", ".join(dead))
        return 1
    finally:
        for proc in procs:
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + GRACEFUL_SHUTDOWN_S + 5
        for proc in procs:
            proc.join(max(deadline - time.monotonic(), 0.1))
            if proc.is_alive():
                proc.kill()
        sock.close()


class Terminated(SystemExit):
    """SIGTERM (`kill`, `docker stop`) as an exception, so the children are stopped on the way out."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated(128 + signum)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def serve(host: str, port: int, storage: str, workers: int, queues: str) -> int:
    """`storage`: a folder (made if missing) or s3://BUCKET/PREFIX (then REDIS_URL must be set)."""
    from service.connections import Limits
    from service.settings import ApiSettings

    # uvicorn handles SIGTERM and SIGINT while it serves, then restores the handlers it found and raises the
    # signal again: with SIGTERM's default handler the process died there, before `finally` stopped the
    # embedded Redis and the workers, and the next `serve` on this storage refused to start
    signal.signal(signal.SIGTERM, _raise_terminated)
    # and a serve started as a script's background job inherits SIGINT ignored: uvicorn still stops on Ctrl-C,
    # restores the ignore and raises the signal again into it, and serve exited 0 as if nothing had stopped it
    signal.signal(signal.SIGINT, _raise_interrupt)
    if is_object_store(storage):
        settings = Settings.from_env(storage=storage)
        logs = settings.scratch_root / "logs"
    else:
        folder = Path(storage).resolve()
        folder.mkdir(parents=True, exist_ok=True)
        storage, logs = str(folder), folder / "logs"
        settings = Settings.from_env(storage=storage)
    embedded = local = None
    url = settings.redis_url
    try:
        if not url:
            folder = settings.storage_root  # a bucket has none: StorageError, saying REDIS_URL is needed
            if running_embedded_url(folder):
                pid = (folder / URL_FILE).read_text().split()[1:2]
                print(f"error: an embedded Redis (pid {pid[0] if pid else '?'}) already serves {folder}: another "
                      "`bullettime serve` runs on it (stop it first), or one was killed and left its Redis running "
                      "(stop that pid); or set REDIS_URL to share one Redis", file=sys.stderr)
                return 2
            embedded = EmbeddedRedis(folder / "redis")
            url = embedded.url
            (folder / URL_FILE).write_text(f"{url} {embedded.proc.pid}\n")
            print(f"embedded redis-server at {url} (data in {folder / 'redis'})", flush=True)
        if workers > 0:
            env = os.environ | {"REDIS_URL": url, env_name(Settings, "storage"): storage}
            local = LocalWorkers(workers, queues, env, logs)
            local.start()
            print(f"{workers} local worker(s) on queues {queues}; logs in {logs}", flush=True)
        api = ApiSettings.from_env(url, storage=storage)
        n = max(api.http_processes, 1)
        print(f"API on http://{host}:{port} (docs at /docs){f', {n} processes' if n > 1 else ''}; storage "
              f"{storage}", flush=True)
        limits = Limits(api.max_connections, api.max_connections_per_client, api.head_timeout_s,
                        api.max_header_line_bytes, api.max_head_bytes)
        if n == 1:
            _serve_http(api, host, port, limits)
        elif _serve_processes(api, host, port, limits, n):
            return 1
    except KeyboardInterrupt:  # SIGINT, raised again by uvicorn after its shutdown
        return 130
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup short
        if local is not None:
            local.stop()
        if embedded is not None:
            (folder / URL_FILE).unlink(missing_ok=True)
            embedded.stop()
    return 0
