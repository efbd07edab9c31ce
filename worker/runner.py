"""`bullettime worker`: an RQ worker on the given queues. Each job runs in a forked work horse, so the parent
never imports torch or touches CUDA; a killed horse frees the worker at once."""
from __future__ import annotations

import logging
import os

from rq import Queue, Worker

from worker.connection import connect
from worker.settings import Settings


def run_worker(redis_url: str, queues: list[str], settings: Settings, burst: bool = False,
               name: str | None = None) -> bool:
    conn = connect(redis_url)
    settings.storage_root.mkdir(parents=True, exist_ok=True)
    os.environ["BULLETTIME_STORAGE"] = str(settings.storage_root.resolve())  # the jobs read it
    w = Worker([Queue(q, connection=conn) for q in queues], connection=conn, name=name,
               job_monitoring_interval=settings.monitor_interval_s,
               maintenance_interval=settings.maintenance_interval_s)
    logging.getLogger("bullettime").setLevel(logging.INFO)
    return w.work(burst=burst, with_scheduler=False, logging_level="INFO")
