"""Housekeeping any long-lived process runs (the API does): re-queue jobs whose worker died, deliver due
webhooks. RQ workers also clean their registries, but only between jobs; this loop keeps the 2-minute
promise when every worker is busy or the dead one was the only one."""
from __future__ import annotations

import logging
import threading

import redis
from rq import Queue
from rq.registry import StartedJobRegistry
from rq.timeouts import TimerDeathPenalty

from worker import webhooks
from worker.queue import CPU, GPU

log = logging.getLogger("bullettime.maintenance")


def requeue_abandoned(conn: redis.Redis) -> None:
    """Jobs whose execution heartbeat lapsed go back on their queue (or fail, when out of retries)."""
    for name in (CPU, GPU):
        q = Queue(name, connection=conn)
        # timer-based: the failure callback's time limit cannot use SIGALRM outside the main thread
        StartedJobRegistry(q.name, connection=conn, job_class=q.job_class,
                           death_penalty_class=TimerDeathPenalty).cleanup()


def run_forever(conn: redis.Redis, stop: threading.Event, interval_s: float = 5.0, reap_every_s: float = 15.0):
    waited = reap_every_s
    while not stop.is_set():
        try:
            if waited >= reap_every_s:
                requeue_abandoned(conn)
                waited = 0.0
            webhooks.dispatch_due(conn)
        except redis.RedisError as e:  # Redis restarting: try again next round
            log.warning("maintenance pass failed: %s", e)
        except Exception:
            log.exception("maintenance pass failed")
        stop.wait(interval_s)
        waited += interval_s


def start_thread(conn: redis.Redis) -> tuple[threading.Thread, threading.Event]:
    stop = threading.Event()
    t = threading.Thread(target=run_forever, args=(conn, stop), name="bullettime-maintenance", daemon=True)
    t.start()
    return t, stop
