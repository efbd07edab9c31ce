"""`bullettime demo`: the product end to end on one machine, the way a studio uses it. It starts
`bullettime serve` (embedded Redis, one local worker), uploads a generated sample clip over HTTP, follows
prepare and training, asks for a bullet-time render and downloads the mp4."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from bullettime.bars import Bar
from worker.connection import free_port


class DemoError(RuntimeError):
    pass


def start_server(storage: Path, log_path: Path, workers: int = 1) -> tuple[subprocess.Popen, str]:
    """`bullettime serve` in a child process on a free port; returns (process, base URL) once it is ready."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}  # the demo brings its own Redis
    with open(log_path, "ab") as log:  # the child keeps its own descriptor
        proc = subprocess.Popen([sys.executable, "-m", "bullettime.cli", "serve", "--port", str(port), "--storage",
                                 str(storage), "--workers", str(workers)], env=env, stdout=log,
                                stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(f"`bullettime serve` exited with {proc.returncode}; see {log_path}")
        try:
            if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    stop_server(proc)  # SIGINT: serve stops its workers and Redis too
    raise DemoError(f"`bullettime serve` was not ready within 90 s; see {log_path}")


def stop_server(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # uvicorn's graceful shutdown, then serve stops workers and Redis
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()  # last resort; its Redis and workers run in their own sessions


def _check(resp: httpx.Response) -> dict:
    if resp.status_code >= 400:
        try:
            err = resp.json()["error"]
            raise DemoError(f"HTTP {resp.status_code} {err['code']}: {err['message']}")
        except (ValueError, KeyError):
            raise DemoError(f"HTTP {resp.status_code}: {resp.text[:300]}") from None
    return resp.json()


def follow(client: httpx.Client, url: str, done: set[str], poll_s: float = 1.0) -> dict:
    """Poll a scene or render until its state is in `done` (or failed / canceled), drawing its progress."""
    bar, stage = None, None
    while True:
        rec = _check(client.get(url))
        if rec.get("stage") != stage:
            if bar is not None:
                bar.close()
            stage = rec.get("stage")
            bar = Bar(stage or rec["state"])
        p = rec.get("progress") or {}
        bar(stage or rec["state"], p.get("fraction", 0.0), p.get("message", rec["state"]))
        if rec["state"] in done | {"failed", "canceled"}:
            bar.close()
            if rec["state"] in ("failed", "canceled"):
                err = rec.get("error") or {}
                raise DemoError(f"{rec['id']} {rec['state']}: {err.get('code')}: {err.get('message')}")
            return rec
        time.sleep(poll_s)


def download(client: httpx.Client, url: str, dest: Path) -> Path:
    tmp = dest.with_name(dest.name + ".part")
    with client.stream("GET", url) as resp:
        if resp.status_code != 200:
            resp.read()
            _check(resp)
        with open(tmp, "wb") as f:
            f.writelines(resp.iter_bytes(1 << 20))
    os.replace(tmp, dest)
    return dest


def run_demo(out_root: Path, minutes: float, frames: int, url: str | None = None, api_key: str | None = None) -> Path:
    """Returns the downloaded shot's path."""
    from nsff_core.synthetic import SyntheticConfig, generate

    out = out_root / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=False)
    print(f"demo: generating a sample bullet-time clip in {out / 'sample'}")
    bar = Bar("synthetic")
    generate(out / "sample", SyntheticConfig(), bar)
    bar.close()
    proc = None
    try:
        if url is None:
            from worker.connection import URL_FILE, connect
            from worker.records import Records

            proc, url = start_server(out / "storage", out / "serve.log")
            print(f"demo: `bullettime serve` is up at {url} (API docs {url}/docs; log {out / 'serve.log'})")
            redis_url = (out / "storage" / URL_FILE).read_text().split()[0]
            api_key, _ = Records(connect(redis_url)).create_key("demo")
        if not api_key:
            raise DemoError("give the server's API key (--api-key or BULLETTIME_API_KEY) with --url")
        with httpx.Client(base_url=url, headers={"X-API-Key": api_key}, timeout=60) as client:
            print("demo: uploading the clip (POST /v1/scenes)")
            with open(out / "sample" / "clip.mp4", "rb") as f:
                scene = _check(client.post("/v1/scenes", params={"name": "demo", "train_minutes": minutes},
                                           content=f, headers={"Content-Type": "video/mp4"}))
            print(f"demo: scene {scene['id']} queued; preparing, then training for {minutes:g} minutes")
            scene = follow(client, f"/v1/scenes/{scene['id']}", {"ready"})
            print(f"  prepared {scene['prepare']['registered']}/{scene['prepare']['frames']} frames "
                  f"(poses from {scene['prepare']['pose_source']}); trained {scene['train']['steps']} steps")
            render = _check(client.post(f"/v1/scenes/{scene['id']}/renders", json={
                "preset": {"name": "bullet", "frames": frames, "time": 0.5}}))
            print(f"demo: render {render['id']}: a {frames}-frame bullet-time sweep, time frozen at 0.5")
            render = follow(client, f"/v1/renders/{render['id']}", {"ready"})
            shot = download(client, render["links"]["video"], out / "shot.mp4")
    finally:
        if proc is not None:
            stop_server(proc)
    r = render["result"]
    how = "textured from the clip's frames" if r.get("textured") else "the trained fields' colours"
    print(f"demo: done. {r['frames']} frames {r['width']}x{r['height']} at {r['fps']:g} fps, {how}")
    print(f"shot: {shot.resolve()}")
    return shot
