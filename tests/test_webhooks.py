"""Webhook deliveries against a real redis-server and real HTTP receivers: one receiver that never answers
holds only its own deliveries (issue 48: it once held every tenant's for 5 s a delivery)."""
from __future__ import annotations

import json
import socket
import time

import pytest

from tests.stack import Receiver
from worker import maintenance, webhooks
from worker.connection import EmbeddedRedis, connect

pytestmark = pytest.mark.service


@pytest.fixture
def conn(tmp_path):
    server = EmbeddedRedis(tmp_path / "redis")
    c = connect(server.url)
    yield c
    c.close()
    server.stop()


def test_a_receiver_that_never_answers_holds_only_its_own(conn):
    hung = socket.socket()  # accepts (the kernel's backlog) and never answers a byte
    hung.bind(("127.0.0.2", 0))
    hung.listen(16)
    hung_url = f"http://127.0.0.2:{hung.getsockname()[1]}/hook"
    good = Receiver()
    threads, stop = maintenance.start(conn, reap_every_s=60, allow_private_webhooks=True)
    try:
        for k in range(3):
            webhooks.enqueue(conn, hung_url, "slow-studio", {"event": "scene.ready", "n": k})
        time.sleep(0.5)  # the hung receiver's deliveries are under way
        sent = time.time()
        for k in range(3):
            webhooks.enqueue(conn, good.url, "other-studio", {"event": "scene.ready", "n": k})
        deadline = time.monotonic() + 10
        while len(good.calls) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
        hung.close()
        good.server.shutdown()
    assert [json.loads(b)["n"] for _, b in good.calls] == [0, 1, 2]  # each receiver's in the order they fell due
    late = max(good.times) - sent
    print(f"the other studio's 3 deliveries arrived {late:.2f} s after they fell due")
    assert late < 1.0, late
