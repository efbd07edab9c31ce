"""The thin queue layer: which RQ queue runs which stage, with what timeout and retries, and how a job is
stopped. Jobs are named by dotted path, so enqueuing never imports the job code (or torch)."""
from __future__ import annotations

import contextlib
import time

import redis
from rq import Callback, Queue, Retry
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus

from worker.settings import Settings

CPU, GPU = "cpu", "gpu"  # prepare runs on CPU workers; training and rendering want a GPU
STAGE_QUEUE = {"prepare": CPU, "train": GPU, "render": GPU}
ON_FAILURE = Callback("worker.jobs.on_stage_failure")


def job_id(stage: str, rid: str) -> str:
    return f"{stage}-{rid}"


def _enqueue(conn: redis.Redis, settings: Settings, stage: str, rid: str, timeout_s: int) -> Job:
    q = Queue(STAGE_QUEUE[stage], connection=conn)
    return q.enqueue_call(f"worker.jobs.{stage}_job", args=(rid,), job_id=job_id(stage, rid), timeout=timeout_s,
                          retry=Retry(max=settings.retries) if settings.retries > 0 else None,
                          on_failure=ON_FAILURE, result_ttl=86400, failure_ttl=7 * 86400,
                          description=f"{stage} {rid}")


def enqueue_prepare(conn: redis.Redis, settings: Settings, scene_id: str) -> Job:
    return _enqueue(conn, settings, "prepare", scene_id, settings.prepare_timeout_s)


def enqueue_train(conn: redis.Redis, settings: Settings, scene_id: str, budget_s: float) -> Job:
    return _enqueue(conn, settings, "train", scene_id, int(budget_s) + settings.train_timeout_margin_s)


def enqueue_render(conn: redis.Redis, settings: Settings, render_id: str) -> Job:
    return _enqueue(conn, settings, "render", render_id, settings.render_timeout_s)


def stop(conn: redis.Redis, stage: str, rid: str) -> str:
    """Cancel a queued job, or kill the work horse of a running one (its worker is free at once).
    Returns what was done: 'canceled', 'stopped' or 'none'."""
    try:
        job = Job.fetch(job_id(stage, rid), connection=conn)
        status = job.get_status()
    except (NoSuchJobError, InvalidJobOperation):
        return "none"
    if status == JobStatus.STARTED:
        with contextlib.suppress(InvalidJobOperation, NoSuchJobError):
            send_stop_job_command(conn, job.id)
            return "stopped"
    if status in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED):
        with contextlib.suppress(InvalidJobOperation):
            job.cancel()
            return "canceled"
    return "none"


def delete_job(conn: redis.Redis, stage: str, rid: str) -> None:
    with contextlib.suppress(NoSuchJobError):
        Job.fetch(job_id(stage, rid), connection=conn).delete()


def _status(conn: redis.Redis, stage: str, rid: str) -> JobStatus | None:
    """The stage job's status, None when there is no such job (or it expired)."""
    try:
        return Job.fetch(job_id(stage, rid), connection=conn).get_status()
    except (NoSuchJobError, InvalidJobOperation):
        return None


def is_pending(conn: redis.Redis, stage: str, rid: str) -> bool:
    """Whether the stage's job is queued, scheduled or running."""
    return _status(conn, stage, rid) in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED, JobStatus.STARTED)


def wait_stopped(conn: redis.Redis, stage: str, rid: str, timeout_s: float = 10.0) -> bool:
    """After `stop`: wait until the job no longer runs (its horse is gone), so its files can be removed."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _status(conn, stage, rid) != JobStatus.STARTED:
            return True
        time.sleep(0.1)
    return False
