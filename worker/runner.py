"""`bullettime worker`: an RQ worker on the given queues. Each job runs in a forked work horse, so the parent
never imports torch or touches CUDA; a killed horse frees the worker at once."""
from __future__ import annotations

import contextlib
import logging
import os
import signal

from rq import Queue, Worker

from worker.connection import connect
from worker.jobs import on_horse_killed
from worker.settings import Settings, env_name
from worker.storage import is_object_store


class BulletTimeWorker(Worker):
    """RQ's worker, except that a warm shutdown (SIGTERM, SIGINT) passes SIGTERM on to the work horse: a
    training stage checkpoints and goes back on the queue at once instead of the shutdown waiting for it
    (RQ alone would wait, then SIGKILL it and lose the steps since the last checkpoint)."""

    heartbeat_grace_s = 60
    pubsub_poll_s = 1.0

    def subscribe(self):
        """RQ's, with its command listener waking every second instead of every 60 s: RQ's shutdown waits for
        that thread without a bound, and where the UNSUBSCRIBE reply did not wake it (a container's worker
        after a training job) `docker stop` waited the whole 60 s and ended in SIGKILL."""
        self.log.info("Worker %s: subscribing to channel %s", self.name, self.pubsub_channel_name)
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(sleep_time=self.pubsub_poll_s, daemon=True,
                                                       exception_handler=self._pubsub_exception_handler)

    def get_heartbeat_ttl(self, job, working_time: float = 0.0) -> int:
        """RQ's heartbeat lifetime (the time to the next heartbeat, at most the job's time left) with this
        server's grace instead of RQ's fixed 60 s: how long a silent worker's job waits to be re-queued."""
        until_next = self.job_monitoring_interval
        if job.timeout and job.timeout > 0:
            until_next = min(job.timeout - working_time, until_next)
        return int(until_next) + self.heartbeat_grace_s

    def request_stop(self, signum, frame):
        super().request_stop(signum, frame)
        if self.horse_pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.horse_pid, signal.SIGTERM)


def run_worker(redis_url: str, queues: list[str], settings: Settings, burst: bool = False,
               name: str | None = None) -> bool:
    conn = connect(redis_url)
    if not is_object_store(settings.storage):
        settings.storage_root.mkdir(parents=True, exist_ok=True)
        settings.storage = str(settings.storage_root.resolve())
    os.environ[env_name(Settings, "storage")] = settings.storage  # the jobs read it
    os.environ[env_name(Settings, "scratch")] = settings.scratch
    w = BulletTimeWorker([Queue(q, connection=conn) for q in queues], connection=conn, name=name,
                         job_monitoring_interval=settings.monitor_interval_s,
                         maintenance_interval=settings.maintenance_interval_s,
                         work_horse_killed_handler=on_horse_killed)
    w.heartbeat_grace_s = settings.heartbeat_grace_s
    logging.getLogger("bullettime").setLevel(logging.INFO)
    return w.work(burst=burst, with_scheduler=False, logging_level="INFO")
