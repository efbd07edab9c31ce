"""Webhook deliveries: queued in Redis on every state change, POSTed with an HMAC-SHA256 signature, retried
with exponential backoff. Any process may run `dispatch_due` (the API does, in its maintenance loop).

Signature header: `BulletTime-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret, "<t>." + body)>`, the
secret being the tenant's webhook secret printed by `bullettime keys create`. Receivers should recompute it
and reject timestamps older than a few minutes (replays).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import secrets
import time
import urllib.error
import urllib.request

import redis

log = logging.getLogger("bullettime.webhooks")
P = "bt:"
HEADER = "BulletTime-Signature"
MAX_ATTEMPTS = 6
BACKOFF_S = (1, 4, 15, 60, 300)  # before attempts 2..6


def sign(secret: str, body: bytes, timestamp: int) -> str:
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={mac}"


def verify(secret: str, body: bytes, header: str, tolerance_s: int = 300) -> bool:
    try:
        parts = dict(p.split("=", 1) for p in header.split(","))
        ts = int(parts["t"])
    except (ValueError, KeyError):
        return False
    if abs(time.time() - ts) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, body, ts), header)


def enqueue(conn: redis.Redis, url: str, tenant: str, payload: dict) -> str:
    did = secrets.token_hex(8)
    body = {"url": url, "tenant": tenant, "payload": payload, "attempt": 0}
    with conn.pipeline() as p:
        p.set(P + f"hook:{did}", json.dumps(body))
        p.zadd(P + "hooks", {did: time.time()})
        p.execute()
    return did


def _post(url: str, body: bytes, signature: str, timeout_s: float) -> int:
    req = urllib.request.Request(url, data=body, method="POST", headers={
        "Content-Type": "application/json", HEADER: signature, "User-Agent": "bullettime-webhooks"})
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return resp.status
    except urllib.error.HTTPError as e:
        return e.code


def dispatch_due(conn: redis.Redis, timeout_s: float = 5.0, batch: int = 20) -> int:
    """Deliver the deliveries that are due; returns how many were attempted."""
    from worker.records import Records

    records = Records(conn)
    due = conn.zrangebyscore(P + "hooks", "-inf", time.time(), start=0, num=batch)
    done = 0
    for raw_id in due:
        if not conn.zrem(P + "hooks", raw_id):  # another dispatcher took it
            continue
        did = raw_id.decode()
        raw = conn.get(P + f"hook:{did}")
        if raw is None:
            continue
        d = json.loads(raw)
        d["attempt"] += 1
        body = json.dumps(d["payload"], sort_keys=True).encode()
        secret = records.webhook_secret(d["tenant"]) or ""
        try:
            status = _post(d["url"], body, sign(secret, body, int(time.time())), timeout_s)
            ok = 200 <= status < 300
            d["last"] = f"HTTP {status}"
        except (urllib.error.URLError, OSError, ValueError) as e:
            ok, d["last"] = False, f"{type(e).__name__}: {e}"
        done += 1
        if ok:
            conn.delete(P + f"hook:{did}")
        elif d["attempt"] >= MAX_ATTEMPTS:
            log.warning("webhook %s to %s given up after %d attempts (%s)", did, d["url"], d["attempt"], d["last"])
            with conn.pipeline() as p:
                p.delete(P + f"hook:{did}")
                p.lpush(P + "hooks:dead", json.dumps(d))
                p.ltrim(P + "hooks:dead", 0, 999)
                p.execute()
        else:
            with conn.pipeline() as p:
                p.set(P + f"hook:{did}", json.dumps(d))
                p.zadd(P + "hooks", {did: time.time() + BACKOFF_S[d["attempt"] - 1]})
                p.execute()
    return done
