"""The compose stack end to end over HTTP, as a studio uses it (run by docker/check.sh once the images are built).

A key, an upload of a real clip, prepare, training with the worker stopped (`docker stop`, SIGTERM) mid-way and
started again (the run must go on from its checkpoint, not start over), a render, the mp4 downloaded and
decoded; then the whole stack taken down and up again with its volumes: the scene, the key and the mp4 must
still be there. Each step's time is printed; any failure exits non-zero with what was seen.
Standard library only: it runs on the host with whatever python3 it has."""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from contextlib import contextmanager
from pathlib import Path

TIMES: list[tuple[str, float]] = []


class CheckFailed(Exception):
    pass


@contextmanager
def step(name: str):
    print(f"-- {name} ...", flush=True)
    t0 = time.monotonic()
    yield
    TIMES.append((name, time.monotonic() - t0))
    print(f"   {name}: {TIMES[-1][1]:.1f} s", flush=True)


class Stack:
    def __init__(self, compose: list[str], url: str):
        self.compose, self.url, self.key = compose, url.rstrip("/"), ""

    def run(self, *args: str, stdin: bytes | None = None, timeout: float = 600) -> str:
        try:
            p = subprocess.run([*self.compose, *args], input=stdin, capture_output=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise CheckFailed(f"{' '.join(args)} did not end in {timeout} s:\n" + "\n".join(
                f"{svc}: {self.logs(svc)[-1500:]}" for svc in ("bucket", "api", "worker-cpu"))) from None
        if p.returncode:
            raise CheckFailed(f"{' '.join(args)} exited {p.returncode}: {p.stderr.decode(errors='replace')[-3000:]}")
        return p.stdout.decode(errors="replace")

    def logs(self, service: str) -> str:
        return subprocess.run([*self.compose, "logs", "--no-color", service], capture_output=True,
                              text=True).stdout

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
                ok=(200,)) -> tuple[int, dict, bytes]:
        req = urllib.request.Request(self.url + path, data=body, method=method,
                                     headers={"X-API-Key": self.key, **(headers or {})})
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                status, hdrs, data = r.status, {k.lower(): v for k, v in r.headers.items()}, r.read()
        except urllib.error.HTTPError as e:
            status, hdrs, data = e.code, {k.lower(): v for k, v in e.headers.items()}, e.read()
        if status not in ok:
            raise CheckFailed(f"{method} {path}: {status} {data[:2000].decode(errors='replace')}")
        return status, hdrs, data

    def get_json(self, path: str) -> dict:
        return json.loads(self.request("GET", path)[2])

    def wait_ready(self, timeout: float) -> None:
        deadline, last = time.monotonic() + timeout, ""
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(self.url + "/readyz", timeout=5) as r:
                    if r.status == 200:
                        return
            except (OSError, urllib.error.URLError) as e:
                last = str(e)
            time.sleep(1)
        raise CheckFailed(f"the API at {self.url} was not ready in {timeout} s ({last}):\n{self.logs('api')[-3000:]}")

    def wait_state(self, path: str, states: set[str], timeout: float, until=None) -> dict:
        """Poll a record until its state is in `states` (or `until(record)` holds); fail on 'failed'."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rec = self.get_json(path)
            if rec["state"] in states or (until and until(rec)):
                return rec
            if rec["state"] == "failed":
                raise CheckFailed(f"{path} failed: {rec.get('error')}\n{self.logs('worker-cpu')[-4000:]}")
            time.sleep(1)
        raise CheckFailed(f"{path} stayed {rec['state']} ({rec.get('progress')}) for {timeout} s\n"
                          f"{self.logs('worker-cpu')[-4000:]}")

    def up(self) -> None:
        self.run("up", "-d", "--scale", "worker-gpu=0")
        self.wait_ready(180)

    def logged_steps(self, scene_id: str) -> list[int]:
        """The steps of a scene's training log, read inside the API container through the project's own storage
        layer (its key layout, whichever store)."""
        code = ("import os, sys; from worker import storage as s; st = s.open_storage("
                "os.environ['BULLETTIME_STORAGE'], '/scratch'); "
                "sys.stdout.buffer.write(st.read_bytes(s.run_key(sys.argv[1]) + '/log.jsonl'))")
        p = subprocess.run([*self.compose, "exec", "-T", "api", "python", "-c", code, scene_id], capture_output=True)
        if p.returncode:
            raise CheckFailed(f"reading {scene_id}'s training log: {p.stderr.decode(errors='replace')[-2000:]}")
        return [json.loads(line)["step"] for line in p.stdout.decode().splitlines()]


def training_step(scene: dict) -> int:
    m = re.search(r"step (\d+)", (scene.get("progress") or {}).get("message", ""))
    return int(m.group(1)) if m else 0


def check(stack: Stack, clip: Path, steps: int) -> None:
    with step("compose up (redis, s3, bucket, api, worker-cpu)"):
        stack.up()

    with step("API key (bullettime keys create, inside the api container)"):
        out = stack.run("exec", "-T", "api", "bullettime", "keys", "create", f"check-{int(time.time())}")
        stack.key = out.splitlines()[1].strip()

    with step(f"upload {clip.name} ({clip.stat().st_size / 1e6:.1f} MB)"):
        query = urllib.parse.urlencode([("preset", "rfct-fast"), ("train_steps", steps), ("max_frames", 16),
                                        ("height", 180), ("config", "train.checkpoint_every=50")])
        _, _, body = stack.request("POST", f"/v1/scenes?{query}", clip.read_bytes(),
                                   {"Content-Type": "video/mp4"}, ok=(202,))
        sid = json.loads(body)["id"]
        print(f"   scene {sid}")

    with step("prepare (frames, COLMAP, flow, masks)"):
        scene = stack.wait_state(f"/v1/scenes/{sid}", {"ready"}, 900, until=lambda r: r["state"] == "training")
        p = scene["prepare"]
        print(f"   {p['registered']} of {p['frames']} frames posed ({p['pose_source']}), flow {p['flow']}, "
              f"depth prior {p['depth_prior']}, working size {p['working_size']}")

    stop_at = steps // 3
    with step(f"train to step {stop_at} of {steps}"):
        stack.wait_state(f"/v1/scenes/{sid}", {"ready"}, 900, until=lambda r: training_step(r) >= stop_at)

    with step("docker stop worker-cpu mid-train (SIGTERM: checkpoint, back on the queue)"):
        stack.run("stop", "worker-cpu")
        scene = stack.get_json(f"/v1/scenes/{sid}")
        if scene["state"] != "training":
            raise CheckFailed(f"after the worker stopped the scene is {scene['state']}, not training: {scene}")
        stopped = re.search(r"stopped by a signal at step (\d+)", stack.logs("worker-cpu"))
        if not stopped:
            raise CheckFailed(f"the worker did not checkpoint on SIGTERM:\n{stack.logs('worker-cpu')[-4000:]}")
        print(f"   stopped at step {stopped.group(1)}")
        before = stack.logged_steps(sid)

    with step("docker start worker-cpu: training resumes and finishes (sources, moment, held-out scores)"):
        stack.run("start", "worker-cpu")
        scene = stack.wait_state(f"/v1/scenes/{sid}", {"ready"}, 1800)
        if scene["train"]["steps"] != steps:
            raise CheckFailed(f"trained {scene['train']['steps']} steps, asked {steps}")
        logged = stack.logged_steps(sid)
        # resumed, not restarted: the log so far kept, then steps after the checkpoint, none twice
        if logged[:len(before)] != before or logged != sorted(set(logged)) or logged[-1] != steps:
            raise CheckFailed(f"the run did not go on from its checkpoint: steps logged before the stop {before}, "
                              f"after {logged}")
        print(f"   steps logged {before[0]}..{before[-1]} before the stop, {logged[len(before)]}..{logged[-1]} after")

    with step("render a bullet shot (8 frames)"):
        _, _, body = stack.request("POST", f"/v1/scenes/{sid}/renders",
                                   json.dumps({"preset": {"name": "bullet", "frames": 8}}).encode(),
                                   {"Content-Type": "application/json"}, ok=(202,))
        rid = json.loads(body)["id"]
        render = stack.wait_state(f"/v1/renders/{rid}", {"ready"}, 900)

    with step("download the mp4 and decode it (ffmpeg, inside the worker container)"):
        _, headers, video = stack.request("GET", render["links"]["video"])
        if headers.get("content-type") != "video/mp4" or video[4:8] != b"ftyp":
            raise CheckFailed(f"not an mp4: {headers.get('content-type')} {video[:16]!r}")
        decoded = stack.run("exec", "-T", "worker-cpu", "python", "-c",
                            "import subprocess, sys, tempfile, imageio_ffmpeg\n"
                            "f = tempfile.NamedTemporaryFile(suffix='.mp4'); f.write(sys.stdin.buffer.read()); f.flush()\n"
                            "p = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), '-i', f.name, '-f', 'null', '-'], "
                            "capture_output=True, text=True); print(p.returncode, p.stderr[-600:])", stdin=video)
        frames = re.findall(r"frame=\s*(\d+)", decoded)
        if not decoded.startswith("0") or not frames or int(frames[-1]) != 8:
            raise CheckFailed(f"ffmpeg did not decode 8 frames: {decoded}")
        digest = hashlib.sha256(video).hexdigest()
        print(f"   {len(video)} bytes, 8 frames decoded, sha256 {digest[:16]}")

    with step("compose down (volumes kept)"):
        stack.run("down")
    with step("compose up again"):
        stack.up()

    with step("after the restart: the key, the scene and the same mp4"):
        scene = stack.get_json(f"/v1/scenes/{sid}")
        if scene["state"] != "ready":
            raise CheckFailed(f"the scene is {scene['state']} after the restart")
        _, _, again = stack.request("GET", render["links"]["video"])
        if hashlib.sha256(again).hexdigest() != digest:
            raise CheckFailed("the mp4 downloaded after the restart differs from the first one")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compose", required=True, help="the compose command line, e.g. 'docker-compose -p P -f A -f B'")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--clip", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=240)
    a = ap.parse_args()
    stack = Stack(a.compose.split(), a.url)
    try:
        check(stack, a.clip, a.steps)
    except CheckFailed as e:
        print(f"FAILED: {e}", file=sys.stderr)
        return 1
    finally:
        print("\nstep times:")
        for name, s in TIMES:
            print(f"  {s:7.1f} s  {name}")
    print("stack check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
