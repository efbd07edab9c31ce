"""Webhook deliveries: queued in Redis on every state change, POSTed with an HMAC-SHA256 signature, retried
with exponential backoff. Any process may run `dispatch_due` (the API does, in its maintenance loop).

Signature header: `BulletTime-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret, "<t>." + body)>`, the
secret being the tenant's webhook secret printed by `bullettime keys create`. Receivers should recompute it
and reject timestamps older than a few minutes (replays).
"""
from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable

import redis

from worker.keyspace import PREFIX as P

log = logging.getLogger("bullettime.webhooks")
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


def url_problem(url: str, allow_private: bool) -> str | None:
    """Why a webhook URL may not be called, or None. Unless `allow_private`, its host must resolve to public
    addresses only: a webhook must not let a tenant make the server call its own network."""
    p = urllib.parse.urlsplit(url)
    if p.scheme not in ("http", "https") or not p.hostname:
        return "it must be an http(s) URL with a host"
    if allow_private:
        return None
    try:
        infos = socket.getaddrinfo(p.hostname, p.port or (443 if p.scheme == "https" else 80),
                                   proto=socket.IPPROTO_TCP)
    except (socket.gaierror, UnicodeError) as e:
        return f"its host {p.hostname} does not resolve ({e})"
    for info in infos:
        ip = ipaddress.ip_address(info[4][0])
        if not ip.is_global:
            return f"its host {p.hostname} is {ip}, not a public address"
    return None


class _NoRedirects(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):
        return None  # a 3xx counts as a failed delivery: redirects could lead past url_problem


_opener = urllib.request.build_opener(_NoRedirects)


def _post(url: str, body: bytes, signature: str, timeout_s: float) -> int:
    req = urllib.request.Request(url, data=body, method="POST", headers={
        "Content-Type": "application/json", HEADER: signature, "User-Agent": "bullettime-webhooks"})
    try:
        with _opener.open(req, timeout=timeout_s) as resp:
            return resp.status
    except urllib.error.HTTPError as e:
        return e.code


def dispatch_due(conn: redis.Redis, secret_of: Callable[[str], str | None], allow_private: bool = False,
                 timeout_s: float = 5.0, batch: int = 20) -> int:
    """Deliver the deliveries that are due, signed with `secret_of(tenant)`; returns how many were attempted."""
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
        secret = secret_of(d["tenant"]) or ""
        problem = url_problem(d["url"], allow_private)  # again at delivery: DNS may have changed
        if problem:
            ok, d["last"], d["attempt"] = False, f"refused: {problem}", MAX_ATTEMPTS
        else:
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
