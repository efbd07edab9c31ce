"""Concurrent clients polling a scene's status against `bullettime serve` (issue 21): requests/s, latency
percentiles and errors.

    python bench/load.py [--clients 50] [--seconds 30] [--http-processes N] [--url URL --api-key KEY]

Without --url it starts `bullettime serve --workers 0` on a temporary storage (embedded Redis, the rate limit
lifted, BULLETTIME_HTTP_PROCESSES=N API processes, default 1), makes a key with `bullettime keys create`, uploads
a small real clip, and polls that scene. Each client sends its next GET /v1/scenes/{id} as soon as the last one
is answered (no think time), so on the project's 2-core machine client and server share the cores. Run it alone:
figures beside another job are not figures.
"""
from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLIP = ROOT.parent / "shared" / "data" / "clips" / "backpack.mp4"


def _free_port() -> int:
    from worker.connection import free_port
    return free_port()


@contextlib.contextmanager
def local_server(storage: Path, processes: int):
    """(base URL, API key) of a fresh `bullettime serve` with one scene's worth of state."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"} | {
        "BULLETTIME_STORAGE": str(storage), "BULLETTIME_RATE_LIMIT_PER_MINUTE": "100000000",
        "BULLETTIME_HTTP_PROCESSES": str(processes)}
    cli = [sys.executable, "-m", "bullettime.cli"]
    with open(storage.parent / "serve.log", "wb") as log:
        proc = subprocess.Popen([*cli, "serve", "--storage", str(storage), "--port", str(port), "--workers", "0"],
                                env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            if proc.poll() is not None:
                raise SystemExit(f"serve exited: {(storage.parent / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.3)
        out = subprocess.run([*cli, "keys", "create", "load"], env=env, cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout
        yield url, out.splitlines()[1].strip()
    finally:
        proc.terminate()
        proc.wait(30)


def a_clip(tmp: Path) -> Path:
    if CLIP.is_file():
        return CLIP
    from tests.stack import write_static_clip  # any real mp4: the scene only has to exist
    return write_static_clip(tmp / "clip.mp4")


async def _one_client(host: str, port: int, request: bytes, deadline: float, latencies: list[float],
                      counts: dict) -> None:
    """Keep-alive HTTP/1.1 on raw asyncio streams: a client this thin leaves the cores to the server (httpx's
    own overhead capped an earlier version of this bench at the same rate for /healthz as for a scene)."""
    reader = writer = None
    while time.perf_counter() < deadline:
        try:
            if writer is None:
                reader, writer = await asyncio.open_connection(host, port)
            t0 = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head.split(b" ", 2)[1])
            length = next((int(h.split(b":", 1)[1]) for h in head.split(b"\r\n")
                           if h.lower().startswith(b"content-length:")), 0)
            await reader.readexactly(length)
            latencies.append(time.perf_counter() - t0)
            counts["non_200"] += status != 200
            if b"connection: close" in head.lower():
                writer.close()
                reader = writer = None
        except (OSError, asyncio.IncompleteReadError, ValueError):
            counts["errors"] += 1
            reader = writer = None
    if writer is not None:
        writer.close()


async def poll(url: str, key: str, path: str, clients: int, seconds: float) -> tuple[list[float], int, int]:
    u = httpx.URL(url)
    request = (f"GET {path} HTTP/1.1\r\nHost: {u.host}:{u.port}\r\nX-API-Key: {key}\r\n\r\n").encode()
    latencies: list[float] = []
    counts = {"errors": 0, "non_200": 0}
    deadline = time.perf_counter() + seconds
    await asyncio.gather(*(_one_client(u.host, u.port, request, deadline, latencies, counts)
                           for _ in range(clients)))
    return latencies, counts["errors"], counts["non_200"]


def cpu_times() -> list[int] | None:
    """The machine's CPU time counters (user, nice, system, idle, iowait, irq, softirq, steal), or None off Linux."""
    try:
        return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None


def machine_share(before: list[int] | None, after: list[int] | None) -> str:
    """Where the machine's CPU time went during the run: a virtual machine's hypervisor can take (steal) a share,
    and then the figures are the host's, not the server's."""
    if not before or not after:
        return ""
    d = [b - a for a, b in zip(before, after)]
    total = sum(d) or 1
    busy, idle, stolen = d[0] + d[1] + d[2] + d[5] + d[6], d[3] + d[4], d[7]
    return (f"; the machine meanwhile: busy {busy / total:.0%}, idle {idle / total:.0%}, stolen by the hypervisor "
            f"{stolen / total:.0%}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--seconds", type=float, default=30)
    p.add_argument("--http-processes", type=int, default=1, help="API processes of the local server")
    p.add_argument("--url")
    p.add_argument("--api-key")
    p.add_argument("--scene", help="the scene to poll (default: one uploaded for the run)")
    p.add_argument("--path", help="poll this path instead of the scene (e.g. /healthz: the client's own ceiling)")
    a = p.parse_args()
    # SIGTERM as an exit, so the local server and its embedded Redis are stopped on the way out (they outlived it)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        if a.url:
            url, key = a.url.rstrip("/"), a.api_key
        else:
            url, key = stack.enter_context(local_server(Path(tmp) / "storage", a.http_processes))
        sid = a.scene
        if sid is None:
            r = httpx.post(url + "/v1/scenes", content=a_clip(Path(tmp)).read_bytes(), headers={"X-API-Key": key},
                           timeout=120)
            r.raise_for_status()
            sid = r.json()["id"]
        before = cpu_times()
        lat, errors, non_200 = asyncio.run(poll(url, key, a.path or f"/v1/scenes/{sid}", a.clients, a.seconds))
        share = machine_share(before, cpu_times())
    ms = np.array(lat) * 1000
    print(f"{a.clients} clients polling {a.path or 'GET /v1/scenes/{id}'} for {a.seconds:g} s against "
          f"{url if a.url else f'bullettime serve --workers 0 ({a.http_processes} API process(es))'}: "
          f"{len(ms) / a.seconds:.0f} requests/s, latency p50 {np.percentile(ms, 50):.1f} ms, "
          f"p99 {np.percentile(ms, 99):.1f} ms, max {ms.max():.1f} ms; {errors} transport errors, "
          f"{non_200} answers other than 200{share}")
    return 0 if errors == 0 and non_200 == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
