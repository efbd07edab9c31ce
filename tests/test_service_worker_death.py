"""A worker SIGKILLed in the middle of training: its work horse dies with it, the job goes back on the queue
within 2 minutes, another worker finishes it from the newest checkpoint, and nothing already made is lost."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.stack import LAPSE_S, QUICK_LAPSE, Stack, upload, wait_for

pytestmark = [pytest.mark.service, pytest.mark.long]


def children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigkilled_worker_job_resumes_from_its_checkpoint(tmp_path, small_clip):
    s = Stack(tmp_path, **QUICK_LAPSE)
    try:
        first = s.start_worker()
        key, _ = s.create_key("survivor")
        with s.client(key) as c:
            sid = upload(c, small_clip, train_steps=150,
                         config=["train.checkpoint_every=10", "train.log_every=5"]).json()["id"]
            run = s.storage / "scenes" / sid / "run"
            deadline = time.monotonic() + 180
            while not any(int(p.stem[5:]) >= 30 for p in (run / "checkpoints").glob("step_*.pt")):
                assert time.monotonic() < deadline, c.get(f"/v1/scenes/{sid}").json()
                time.sleep(0.2)
            horses = children(first.pid)
            assert len(horses) == 1, "the training job runs in a work horse"
            os.kill(first.pid, signal.SIGKILL)
            killed_at = time.time()
            deadline = time.monotonic() + 10
            while any(alive(h) for h in horses):  # they do not outlive their worker
                assert time.monotonic() < deadline, "a child process kept running after its worker died"
                time.sleep(0.1)
            steps_at_kill = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
            ckpt_at_kill = max(int(p.stem[5:]) for p in (run / "checkpoints").glob("step_*.pt"))

            s.start_worker()
            deadline = time.monotonic() + 240
            while (scene := c.get(f"/v1/scenes/{sid}").json())["progress"]["updated_at"] < killed_at + 1:
                assert time.monotonic() < deadline, scene
                time.sleep(0.5)
            requeued_s = time.time() - killed_at
            print(f"SIGKILL -> training running again on the new worker after {requeued_s:.0f} s")
            assert requeued_s < LAPSE_S + 40  # the lapse, then a new work horse loading the scene
            scene = wait_for(c, f"/v1/scenes/{sid}", {"ready", "failed"}, 240, s)
            assert scene["state"] == "ready", scene["error"]
            assert scene["train"]["steps"] == 150
            assert "stopped responding" in scene["last_attempt_error"]

        # the second attempt went on from the checkpoint: its first logged step follows that checkpoint
        steps = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
        assert steps[: len(steps_at_kill)] == steps_at_kill
        resumed = steps[len(steps_at_kill):]
        assert resumed[0] == ckpt_at_kill + 5 and resumed[-1] == 150, (ckpt_at_kill, resumed)
        assert not list(run.parent.glob("run.incomplete-*"))  # the run was continued, not restarted
        # nothing made before the kill is lost
        kept = s.storage / "scenes" / sid / "upload" / "clip.mp4"
        assert hashlib.sha256(kept.read_bytes()).hexdigest() == scene["input"]["sha256"]
        assert (s.storage / "scenes" / sid / "scene" / "transforms.json").is_file()
    finally:
        s.close()


def test_killed_horse_is_retried_and_shutdown_checkpoints_without_spending_a_retry(tmp_path, small_clip):
    from rq.job import Job

    s = Stack(tmp_path)
    try:
        w = s.start_worker()
        key, _ = s.create_key("resilient")
        with s.client(key) as c:
            sid = upload(c, small_clip, train_steps=200,
                         config=["train.checkpoint_every=10", "train.log_every=5"]).json()["id"]
            run = s.storage / "scenes" / sid / "run"
            ckpts = run / "checkpoints"

            def newest() -> int:
                return max((int(p.stem[5:]) for p in ckpts.glob("step_*.pt")), default=0)

            def wait(cond, what: str, timeout: float = 120):
                deadline = time.monotonic() + timeout
                while not cond():
                    assert time.monotonic() < deadline, (what, c.get(f"/v1/scenes/{sid}").json())
                    time.sleep(0.2)

            # 1. the horse alone is SIGKILLed (the OOM killer's way): the failure is recorded, the same
            #    worker takes the job again and goes on from the checkpoint
            wait(lambda: newest() >= 20, "a checkpoint")
            (horse,) = children(w.pid)
            os.kill(horse, signal.SIGKILL)
            wait(lambda: "signal 9" in (c.get(f"/v1/scenes/{sid}").json().get("last_attempt_error") or ""),
                 "the killed attempt recorded")
            wait(lambda: bool(children(w.pid)) and children(w.pid) != [horse], "a new horse", 30)
            job = Job.fetch(f"train-{sid}", connection=s.conn)
            assert job.retries_left == 1

            # 2. the worker is asked to stop (SIGTERM): training checkpoints at once, the worker exits, and
            #    the stage is back on the queue with its retries untouched
            before = newest()
            wait(lambda: newest() > before, "training going on after the retry")
            w.send_signal(signal.SIGTERM)
            try:
                w.wait(30)
            except subprocess.TimeoutExpired:  # seen once in a full run, not reproduced alone: keep the evidence
                pytest.fail(f"the worker did not exit within 30 s of SIGTERM; horse: {children(w.pid)}; scene: "
                            f"{c.get(f'/v1/scenes/{sid}').json()}\n{s.log('worker-0')}")
            scene = c.get(f"/v1/scenes/{sid}").json()
            assert scene["state"] == "training" and "interrupted" in scene["last_attempt_error"]
            logged = [json.loads(x)["step"] for x in (run / "log.jsonl").read_text().splitlines()]
            assert newest() >= logged[-1]  # the checkpoint on SIGTERM holds every logged step
            job = Job.fetch(f"train-{sid}", connection=s.conn)
            assert job.get_status() == "queued" and job.retries_left == 1

            s.start_worker()
            scene = wait_for(c, f"/v1/scenes/{sid}", {"ready", "failed"}, 300, s)
            assert scene["state"] == "ready" and scene["train"]["steps"] == 200, scene
    finally:
        s.close()


def test_a_stage_past_its_time_limit_fails_with_timeout(tmp_path, small_clip):
    s = Stack(tmp_path, BULLETTIME_PREPARE_TIMEOUT_S="1", BULLETTIME_RETRIES="0")
    try:
        s.start_worker()
        key, _ = s.create_key("slowpoke")
        with s.client(key) as c:
            sid = upload(c, small_clip).json()["id"]
            scene = wait_for(c, f"/v1/scenes/{sid}", {"failed", "ready"}, 60, s)
            assert scene["state"] == "failed" and scene["error"]["code"] == "timeout", scene
            assert "time limit" in scene["error"]["message"]
            assert c.get("/readyz").json()["checks"]["workers"] == 1  # the worker itself lives on
    finally:
        s.close()
