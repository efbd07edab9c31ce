"""Webhook deliveries: queued in Redis on every state change, POSTed with an HMAC-SHA256 signature, retried
with exponential backoff, concurrently across receivers. Any process may run a `Dispatcher` (the API does, in its
maintenance loop).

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
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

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


def _receiver(url: str) -> str:
    """Who receives a delivery: its URL's scheme, host and port (one studio's endpoint)."""
    p = urllib.parse.urlsplit(url)
    return f"{p.scheme}://{p.netloc}"


class Dispatcher:
    """Delivers the due deliveries, signed with `secret_of(tenant)`, concurrently across receivers (at most
    `workers` at once) and one at a time, in the order they fell due, for each receiver: a receiver that never
    answers holds only its own deliveries, for `timeout_s` each. A delivery is claimed (taken off the schedule)
    as its attempt starts, so several dispatchers (API processes) share the work and none is lost in a queue."""

    def __init__(self, conn: redis.Redis, secret_of: Callable[[str], str | None], allow_private: bool = False,
                 timeout_s: float = 5.0, workers: int = 16):
        self.conn, self.secret_of, self.allow_private, self.timeout_s = conn, secret_of, allow_private, timeout_s
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="bullettime-webhook")
        self._busy: set[str] = set()
        self._lock = threading.Lock()

    def dispatch_due(self, batch: int = 500) -> int:
        """Hand the due deliveries of receivers not busy to the pool (returns at once); how many were handed."""
        due = self.conn.zrangebyscore(P + "hooks", "-inf", time.time(), start=0, num=batch)
        ids = [raw_id.decode() for raw_id in due]
        groups: dict[str, list[str]] = {}
        for did, raw in zip(ids, self.conn.mget([P + f"hook:{did}" for did in ids]) if ids else ()):
            if raw is None:  # delivered or given up by another dispatcher meanwhile
                continue
            groups.setdefault(_receiver(json.loads(raw)["url"]), []).append(did)
        handed = 0
        for receiver, theirs in groups.items():
            with self._lock:
                if receiver in self._busy:
                    continue
                self._busy.add(receiver)
            self._pool.submit(self._deliver_all, receiver, theirs)
            handed += len(theirs)
        return handed

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _deliver_all(self, receiver: str, ids: list[str]) -> None:
        try:
            for did in ids:
                if self.conn.zrem(P + "hooks", did):  # else another dispatcher took it
                    self._deliver(did)
        except Exception:
            log.exception("webhook deliveries to %s failed", receiver)
        finally:
            with self._lock:
                self._busy.discard(receiver)

    def _deliver(self, did: str) -> None:
        conn = self.conn
        raw = conn.get(P + f"hook:{did}")
        if raw is None:
            return
        d = json.loads(raw)
        d["attempt"] += 1
        body = json.dumps(d["payload"], sort_keys=True).encode()
        secret = self.secret_of(d["tenant"]) or ""
        problem = url_problem(d["url"], self.allow_private)  # again at delivery: DNS may have changed
        if problem:
            ok, d["last"], d["attempt"] = False, f"refused: {problem}", MAX_ATTEMPTS
        else:
            try:
                status = _post(d["url"], body, sign(secret, body, int(time.time())), self.timeout_s)
                ok = 200 <= status < 300
                d["last"] = f"HTTP {status}"
            except (urllib.error.URLError, OSError, ValueError) as e:
                ok, d["last"] = False, f"{type(e).__name__}: {e}"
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
