"""The queue worker's own changes to RQ's (worker/runner.py), against a real redis-server."""
from __future__ import annotations

import time

from rq import Queue

from worker.connection import EmbeddedRedis, connect
from worker.runner import BulletTimeWorker


def test_the_command_listener_stops_within_its_poll_even_when_nothing_wakes_it(tmp_path):
    """A shutdown joins the listener thread with no bound; it must notice the stop by itself (RQ's own listener
    sleeps 60 s in a read, which is what held a `docker stop` for a minute)."""
    server = EmbeddedRedis(tmp_path / "redis")
    try:
        conn = connect(server.url)
        w = BulletTimeWorker([Queue("cpu", connection=conn)], connection=conn)
        w.subscribe()
        assert w.pubsub_thread.is_alive()
        time.sleep(0.3)  # the thread is inside its blocking read
        t0 = time.monotonic()
        w.pubsub_thread.stop()  # no UNSUBSCRIBE first: no reply arrives to wake the read
        waited = time.monotonic() - t0
        assert not w.pubsub_thread.is_alive()
        assert waited < w.pubsub_poll_s + 1.0, waited
        w.pubsub.close()
    finally:
        server.stop()
