"""Housekeeping any long-lived process runs (the API does): re-queue jobs whose worker died, deliver due
webhooks. RQ workers also clean their registries, but only between jobs; this loop keeps the 2-minute
promise when every worker is busy or the dead one was the only one."""
from __future__ import annotations

import logging
import threading
import time

import redis
from rq import Queue
from rq.registry import StartedJobRegistry
from rq.timeouts import TimerDeathPenalty

from worker import webhooks
from worker.queue import CPU, GPU
from worker.records import Records

log = logging.getLogger("bullettime.maintenance")


def requeue_abandoned(conn: redis.Redis) -> None:
    """Jobs whose execution heartbeat lapsed go back on their queue (or fail, when out of retries)."""
    for name in (CPU, GPU):
        q = Queue(name, connection=conn)
        # timer-based: the failure callback's time limit cannot use SIGALRM outside the main thread
        StartedJobRegistry(q.name, connection=conn, job_class=q.job_class,
                           death_penalty_class=TimerDeathPenalty).cleanup()


def _loop(stop: threading.Event, every_s: float, name: str, work) -> None:
    while not stop.is_set():
        t0 = time.monotonic()
        try:
            work()
        except redis.RedisError as e:  # Redis restarting: try again next round
            log.warning("%s failed: %s", name, e)
        except Exception:
            log.exception("%s failed", name)
        stop.wait(max(every_s - (time.monotonic() - t0), min(every_s, 0.5)))


def start(conn: redis.Redis, reap_every_s: float, allow_private_webhooks: bool = False,
          deliver_every_s: float = 0.25) -> tuple[list[threading.Thread], threading.Event]:
    """Two daemon threads, so webhook deliveries never delay re-queuing a dead worker's job; the deliveries
    themselves run in the dispatcher's pool (`webhooks.Dispatcher`), so the due ones are handed over every
    `deliver_every_s` however long a receiver takes."""
    stop = threading.Event()
    dispatcher = webhooks.Dispatcher(conn, Records(conn).webhook_secret, allow_private_webhooks)

    def deliver_until_stopped() -> None:
        try:
            _loop(stop, deliver_every_s, "webhooks", dispatcher.dispatch_due)
        finally:
            dispatcher.close()

    threads = [
        threading.Thread(target=_loop, args=(stop, reap_every_s, "re-queue", lambda: requeue_abandoned(conn)),
                         name="bullettime-requeue", daemon=True),
        threading.Thread(target=deliver_until_stopped, name="bullettime-webhooks", daemon=True)]
    for t in threads:
        t.start()
    return threads, stop
