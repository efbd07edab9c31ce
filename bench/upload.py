"""Upload throughput of a large clip, and the API's memory meanwhile (issue 22): the same clip posted to
`bullettime serve --workers 0` with a storage folder and with an S3 bucket (a real SeaweedFS server).

    python bench/upload.py [--gb 1.0] [--backends folder,s3]

It makes an mp4 of about --gb (Motion-JPEG noise at 1280x720: a real, decodable video, written fast) once,
then for each backend starts Redis (and weed), the API, makes a key and POSTs the clip streamed from disk,
sampling the API process's resident memory every 50 ms. Prints MB/s (the whole request: receive, probe, store)
and the API's RSS before and at its peak. Run it alone on the machine.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.s3server import S3Server  # noqa: E402
from worker.connection import EmbeddedRedis, free_port  # noqa: E402


def make_clip(path: Path, gb: float) -> Path:
    import imageio_ffmpeg

    frames = max(int(gb * 1e9 / 0.69e6), 10)  # MJPEG q=2 of this noise: about 0.69 MB a 1280x720 frame
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "lavfi", "-i",
           f"nullsrc=s=1280x720:r=30:d={frames / 30},geq=random(1)*255:128:128", "-c:v", "mjpeg", "-q:v", "2",
           "-pix_fmt", "yuvj420p", "-movflags", "+faststart", str(path)]
    subprocess.run(cmd, check=True)
    return path


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def run(backend: str, clip: Path, work: Path) -> dict:
    redis = EmbeddedRedis(work / "redis")
    s3 = S3Server(work / "s3") if backend == "s3" else None
    env = os.environ | {"REDIS_URL": redis.url, "BULLETTIME_MAX_UPLOAD_BYTES": str(8 * 1024**3)}
    env |= ({"BULLETTIME_STORAGE": s3.url("bench"), "BULLETTIME_SCRATCH": str(work / "scratch"), **s3.env} if s3
            else {"BULLETTIME_STORAGE": str(work / "storage")})
    port = free_port()
    api = subprocess.Popen([sys.executable, "-m", "bullettime.cli", "serve", "--port", str(port), "--workers", "0"],
                           env=env, stdout=open(work / "api.log", "ab"), stderr=subprocess.STDOUT)
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(300):
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        key = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "bench"], env=env,
                             capture_output=True, text=True, check=True).stdout.splitlines()[1].strip()
        before = rss_mb(api.pid)
        peak, done = [before], threading.Event()

        def sample():
            while not done.wait(0.05):
                peak.append(rss_mb(api.pid))

        threading.Thread(target=sample, daemon=True).start()
        t0 = time.perf_counter()
        with open(clip, "rb") as f:
            r = httpx.post(url + "/v1/scenes", content=f, headers={"X-API-Key": key, "Content-Type": "video/mp4"},
                           timeout=3600)
        seconds = time.perf_counter() - t0
        done.set()
        assert r.status_code == 202, r.text
        size = clip.stat().st_size
        return {"backend": backend, "MB": size / 1e6, "s": seconds, "MB/s": size / 1e6 / seconds,
                "rss_before_MB": before, "rss_peak_MB": max(peak)}
    finally:
        api.terminate()
        api.wait(30)
        if s3:
            s3.close()
        redis.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gb", type=float, default=1.0)
    ap.add_argument("--backends", default="folder,s3")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bt-upload-") as tmp:
        clip = make_clip(Path(tmp) / "big.mp4", a.gb)
        print(f"clip: {clip.stat().st_size / 1e6:.0f} MB")
        print("| storage | MB | seconds | MB/s | API RSS before | API RSS peak |\n|---|---|---|---|---|---|")
        for b in a.backends.split(","):
            work = Path(tmp) / b
            work.mkdir()
            f = run(b, clip, work)
            print(f"| {b} | {f['MB']:.0f} | {f['s']:.1f} | {f['MB/s']:.0f} | {f['rss_before_MB']:.0f} MB | "
                  f"{f['rss_peak_MB']:.0f} MB |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
