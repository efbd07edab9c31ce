"""Records in Redis, as JSON: API keys and tenants, scenes, renders, and the indices that list them.

Every state change goes through `Records.transition`, an optimistic (WATCH/MULTI) transaction, so a worker's
progress update can never undo a cancel made by the API a moment earlier; each change also queues the
resource's webhook (see webhooks.py).
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import secrets
import time

import redis

from worker import webhooks
from worker.keyspace import PREFIX as P

SCENE_STATES = ("queued", "preparing", "training", "ready", "failed", "canceled")
RENDER_STATES = ("queued", "rendering", "ready", "failed", "canceled")
TERMINAL = {"scene": {"ready", "failed", "canceled"}, "render": {"ready", "failed", "canceled"}}
ACTIVE = {"scene": set(SCENE_STATES) - TERMINAL["scene"], "render": set(RENDER_STATES) - TERMINAL["render"]}


def now() -> float:
    return round(time.time(), 3)


def hash_key(secret: str) -> str:
    # API keys are 256-bit random tokens, so one SHA-256 is enough (no dictionary to slow down)
    return hashlib.sha256(secret.encode()).hexdigest()


def _active_key(tenant: str) -> str:
    """The set of a tenant's queued or running jobs (`kind:id`) and of its reserved slots (`slot:token`)."""
    return P + f"t:{tenant}:active"


def _slots_key(tenant: str) -> str:
    """When each reserved slot lapses (a request that died holding one gives it back then)."""
    return P + f"t:{tenant}:slots"


# take a slot when the tenant has fewer than ARGV[1] active jobs and slots, in one step (Lua runs atomically):
# a check followed by a separate create let 10 parallel requests past a limit of 4
_RESERVE = """
for _, m in ipairs(redis.call('zrangebyscore', KEYS[2], '-inf', ARGV[3])) do
  redis.call('srem', KEYS[1], m)
  redis.call('zrem', KEYS[2], m)
end
local n = redis.call('scard', KEYS[1])
if n >= tonumber(ARGV[1]) then return -n - 1 end
redis.call('sadd', KEYS[1], ARGV[2])
redis.call('zadd', KEYS[2], ARGV[3] + ARGV[4], ARGV[2])
return n
"""


SLOT = "slot:"  # an active-set member held for an upload under way, not yet a job
MAX_NAME_CHARS = 100  # a key's name and its tenant's: shown in listings, logs and the page


def _stored_key(tenant: str) -> str:
    """{scene or render id: the bytes it keeps in storage}: what the tenant's storage quota counts."""
    return P + f"t:{tenant}:stored"


# a new upload's bytes, counted against the quota ARGV[3] (0: none) with the rest in one step, as slots are
_CLAIM = """
local used = 0
for _, v in ipairs(redis.call('hvals', KEYS[1])) do used = used + tonumber(v) end
local quota = tonumber(ARGV[3])
if quota > 0 and used + tonumber(ARGV[2]) > quota then return -used - 1 end
redis.call('hset', KEYS[1], ARGV[1], ARGV[2])
return used + tonumber(ARGV[2])
"""
# a finished stage's measured footprint, kept only while its record exists (a deleted scene stays uncounted)
_MEASURED = """
if redis.call('exists', KEYS[2]) == 1 then redis.call('hset', KEYS[1], ARGV[1], ARGV[2]) end
"""


def _session_key(token_hash: str) -> str:
    return P + f"session:{token_hash}"


def _key_sessions(key_hash: str) -> str:
    """The sessions opened with a key, so that revoking the key ends them."""
    return P + f"keysessions:{key_hash}"


# resolve a key (ARGV[1] its hash, or "session": KEYS[1] holds the hash) and count the request in its rate
# window (ARGV[2] the window number, ARGV[3] the counter's lifetime): the key, rate and session lookups one
# round trip instead of three. An address's failures are a sliding window (a sorted set of their times, ARGV[6]
# now, ARGV[7] the window's length, ARGV[8] a unique member): a fixed minute let a guesser split a burst across
# its boundary, twice the limit in a few seconds. Full, it returns the oldest failure's time (when room opens).
_AUTHORIZE = """
local fails = '""" + P + """authfail:' .. ARGV[4]
local now = tonumber(ARGV[6])
redis.call('zremrangebyscore', fails, '-inf', now - tonumber(ARGV[7]))
if redis.call('zcard', fails) >= tonumber(ARGV[5]) then
  return {'throttled', redis.call('zrange', fails, 0, 0, 'withscores')[2]}
end
local h = ARGV[1]
local keys = KEYS[1]
local rec = false
if h == 'session' then
  h = redis.call('get', KEYS[1])
  keys = KEYS[2]
end
if h then rec = redis.call('hget', keys, h) end
if not rec then
  redis.call('zadd', fails, now, ARGV[8])
  redis.call('expire', fails, math.ceil(tonumber(ARGV[7])) + 5)
  return false
end
local counter = '""" + P + """rate:' .. h .. ':' .. ARGV[2]
local n = redis.call('incr', counter)
redis.call('expire', counter, ARGV[3])
return {h, rec, n}
"""


def _idem_key(tenant: str, key: str) -> str:
    return P + f"idem:{tenant}:{hashlib.sha256(key.encode()).hexdigest()}"


ID_PREFIX = {"scene": "scn_", "render": "rnd_"}
ID_BYTES = 8  # random bytes, written as twice as many hex digits
_ID = {kind: re.compile(re.escape(prefix) + f"[0-9a-f]{{{2 * ID_BYTES}}}") for kind, prefix in ID_PREFIX.items()}


def new_id(kind: str) -> str:
    return ID_PREFIX[kind] + secrets.token_hex(ID_BYTES)


def is_id(kind: str, rid: str) -> bool:
    """Whether rid has the exact form of a `kind` id: anything else (`scn_x:renders`, which names another
    Redis key) never reaches Redis."""
    return kind in _ID and isinstance(rid, str) and _ID[kind].fullmatch(rid) is not None


class AuthThrottled(Exception):
    """Too many failed authentications from one address in the last window; `reset_s` until one ages out."""

    def __init__(self, reset_s: int):
        self.reset_s = reset_s
        super().__init__(f"throttled for {reset_s} s")


class Records:
    def __init__(self, conn: redis.Redis):
        self.r = conn

    # -- keys and tenants ----------------------------------------------------------------------------------
    def create_key(self, name: str, tenant: str | None = None) -> tuple[str, dict]:
        """A new API key; returns (the secret, shown once, and its record). Only the hash is stored.
        Without `tenant` the key gets a new tenant of its own name; joining an existing tenant (and seeing
        its scenes) takes naming it."""
        for what, text in (("name", name), ("tenant", tenant or "")):
            if len(text) > MAX_NAME_CHARS:
                raise ValueError(f"the key's {what} is {len(text)} characters long; use at most {MAX_NAME_CHARS}")
            if any(not c.isprintable() for c in text) or text != text.strip():
                raise ValueError(f"the key's {what} {text!r} has a control character (a line break, a tab) or "
                                 "leading or trailing spaces: it would break logs and listings; use printable text")
        secret = "bt_" + secrets.token_urlsafe(32)
        if tenant is None:
            tenant = name
            if not self.r.sadd(P + "tenants", tenant):
                raise ValueError(f"a tenant {name!r} exists; to add a key to it pass --tenant {name} (the key "
                                 "will see that tenant's scenes), else choose another name")
        self.r.sadd(P + "tenants", tenant)
        rec = {"name": name, "tenant": tenant, "created_at": now()}
        h = hash_key(secret)
        if not self.r.hsetnx(P + "keynames", name, h):
            raise ValueError(f"a key named {name!r} exists; choose another name or revoke it first")
        self.r.hset(P + "keys", h, json.dumps(rec))
        self.r.setnx(P + f"tenant:{tenant}:webhook_secret", "whsec_" + secrets.token_urlsafe(32))
        return secret, rec

    def list_keys(self) -> list[dict]:
        return sorted((json.loads(v) for v in self.r.hvals(P + "keys")), key=lambda k: k["created_at"])

    def revoke_key(self, name: str) -> bool:
        """Remove a key and every browser session opened with it."""
        h = self.r.hget(P + "keynames", name)
        if h is None:
            return False
        h = h.decode()
        sessions = [m.decode() for m in self.r.smembers(_key_sessions(h))]
        with self.r.pipeline() as p:
            p.hdel(P + "keys", h)
            p.hdel(P + "keynames", name)
            p.delete(_key_sessions(h), *(_session_key(s) for s in sessions))
            p.execute()
        return True

    # -- browser sessions: a random token in the page's cookie stands for a key, never the key itself -----------
    def open_session(self, key_hash: str, ttl_s: int) -> str:
        """A new session token for the key whose hash is `key_hash`, valid `ttl_s` seconds (only its hash is
        stored, as for keys)."""
        token = "bts_" + secrets.token_urlsafe(32)
        h = hash_key(token)
        with self.r.pipeline() as p:
            p.set(_session_key(h), key_hash, ex=ttl_s)
            p.sadd(_key_sessions(key_hash), h)
            p.expire(_key_sessions(key_hash), ttl_s)  # the newest session's lifetime: older ones end sooner
            p.execute()
        return token

    def close_session(self, token: str) -> None:
        h = hash_key(token)
        key_hash = self.r.getdel(_session_key(h))
        if key_hash is not None:
            self.r.srem(_key_sessions(key_hash.decode()), h)

    def webhook_secret(self, tenant: str) -> str | None:
        v = self.r.get(P + f"tenant:{tenant}:webhook_secret")
        return v.decode() if v else None

    # -- scenes and renders --------------------------------------------------------------------------------
    @staticmethod
    def _key(kind: str, rid: str) -> str:
        return P + f"{kind}:{rid}"

    def create(self, kind: str, rec: dict, slot: str | None = None) -> dict:
        """Store a new record; a slot reserved for it (`reserve_slot`) becomes its entry in the active set."""
        # listed by a creation sequence number: unique, so paging never skips records made in the same instant
        rec = rec | {"kind": kind, "created_at": now(), "updated_at": now(), "seq": self.r.incr(P + "seq")}
        score = rec["seq"]
        with self.r.pipeline() as p:
            p.set(self._key(kind, rec["id"]), json.dumps(rec))
            p.zadd(P + f"t:{rec['tenant']}:{kind}s", {rec["id"]: score})
            if kind == "render":
                p.zadd(P + f"scene:{rec['scene_id']}:renders", {rec["id"]: score})
            if rec["state"] not in TERMINAL[kind]:
                p.sadd(_active_key(rec["tenant"]), f"{kind}:{rec['id']}")
            if slot is not None:
                p.srem(_active_key(rec["tenant"]), slot)
                p.zrem(_slots_key(rec["tenant"]), slot)
            p.execute()
        self._notify(rec)
        return rec

    def get(self, kind: str, rid: str) -> dict | None:
        if not is_id(kind, rid):  # a malformed id is no record (and must not name another key)
            return None
        raw = self.r.get(self._key(kind, rid))
        return json.loads(raw) if raw else None

    def transition(self, kind: str, rid: str, state: str | None = None, *, only_from: set[str] | None = None,
                   **fields) -> dict | None:
        """Set fields (and maybe a new state) atomically. Returns the new record, or None when the record is
        gone or its state is not in `only_from` (e.g. a worker finding its scene canceled)."""
        key = self._key(kind, rid)
        out: dict = {}

        def tx(pipe: redis.client.Pipeline):
            raw = pipe.get(key)
            if raw is None:
                out["rec"] = None
                return
            rec = json.loads(raw)
            if only_from is not None and rec["state"] not in only_from:
                out["rec"] = None
                return
            changed = state is not None and state != rec["state"]
            new = rec | fields | ({"state": state} if state else {}) | {"updated_at": now()}
            pipe.multi()
            pipe.set(key, json.dumps(new))
            if new["state"] in TERMINAL[kind]:
                pipe.srem(_active_key(rec["tenant"]), f"{kind}:{rid}")
            out["rec"], out["changed"] = new, changed

        self.r.transaction(tx, key)
        rec = out["rec"]
        if rec is not None and out.get("changed"):
            self._notify(rec)
        return rec

    def page(self, kind: str, tenant: str, limit: int, before: int | None = None,
             scene_id: str | None = None) -> tuple[list[dict], int | None]:
        """Newest first; `before` is the cursor (the `seq`) of the previous page's last item (exclusive)."""
        index = P + (f"scene:{scene_id}:renders" if scene_id else f"t:{tenant}:{kind}s")
        hi = f"({before}" if before is not None else "+inf"
        ids = self.r.zrevrangebyscore(index, hi, "-inf", start=0, num=limit + 1, withscores=True)
        items = [rec for rid, _ in ids[:limit] if (rec := self.get(kind, rid.decode())) and rec["tenant"] == tenant]
        more = len(ids) > limit
        return items, (int(ids[limit - 1][1]) if more and limit > 0 else None)

    def reserve_slot(self, tenant: str, limit: int, ttl_s: float = 3600) -> tuple[str | None, int]:
        """(a slot token, or None when the tenant's active jobs and reserved slots already reach `limit`;
        how many it had). Give it to `create`, or back with `release_slot`; one not given back lapses after
        `ttl_s` (the longest an upload may take)."""
        slot = SLOT + secrets.token_hex(8)
        n = int(self.r.eval(_RESERVE, 2, _active_key(tenant), _slots_key(tenant), limit, slot, time.time(), ttl_s))
        return (slot, n) if n >= 0 else (None, -n - 1)

    def active_jobs(self, tenant: str) -> tuple[int, int]:
        """(all the tenant's slots held: its scenes and renders queued or running and its requests under way,
        uploads included; of them, the requests under way). What `reserve_slot` counts against the limit, less
        the slots that have lapsed."""
        with self.r.pipeline() as p:
            p.smembers(_active_key(tenant))
            p.zrangebyscore(_slots_key(tenant), "-inf", time.time())
            members, lapsed = p.execute()
        held = members - set(lapsed)
        under_way = sum(1 for m in held if m.startswith(SLOT.encode()))
        return len(held), under_way

    def release_slot(self, tenant: str, slot: str) -> None:
        """Give a reserved slot back (nothing happens once `create` has made it a job's)."""
        with self.r.pipeline() as p:
            p.srem(_active_key(tenant), slot)
            p.zrem(_slots_key(tenant), slot)
            p.execute()

    # -- the tenant's stored bytes ----------------------------------------------------------------------
    def stored_bytes(self, tenant: str) -> int:
        return sum(int(v) for v in self.r.hvals(_stored_key(tenant)))

    def claim_storage(self, tenant: str, rid: str, nbytes: int, quota: int) -> tuple[bool, int]:
        """(whether `nbytes` more fit the tenant's `quota` (0: no quota) and are now counted for `rid`; the
        bytes it then stores, or stored before, when refused)."""
        n = int(self.r.eval(_CLAIM, 1, _stored_key(tenant), rid, nbytes, quota))
        return (True, n) if n >= 0 else (False, -n - 1)

    def release_storage(self, tenant: str, rid: str) -> None:
        self.r.hdel(_stored_key(tenant), rid)

    def measured(self, kind: str, rid: str, tenant: str, nbytes: int) -> None:
        """What the record `rid` now keeps in storage, after a stage wrote its files."""
        self.r.eval(_MEASURED, 2, _stored_key(tenant), self._key(kind, rid), rid, nbytes)

    def delete(self, kind: str, rid: str) -> None:
        rec = self.get(kind, rid)
        if rec is None:
            return
        with self.r.pipeline() as p:
            p.delete(self._key(kind, rid))
            p.hdel(_stored_key(rec["tenant"]), rid)
            p.zrem(P + f"t:{rec['tenant']}:{kind}s", rid)
            p.srem(_active_key(rec["tenant"]), f"{kind}:{rid}")
            if kind == "render":
                p.zrem(P + f"scene:{rec['scene_id']}:renders", rid)
                p.srem(P + f"scene:{rec['scene_id']}:waiting", rid)
            else:
                p.delete(P + f"scene:{rid}:renders", P + f"scene:{rid}:waiting")
            p.execute()

    def render_ids(self, scene_id: str) -> list[str]:
        return [x.decode() for x in self.r.zrange(P + f"scene:{scene_id}:renders", 0, -1)]

    # -- renders waiting for their scene's training ------------------------------------------------------
    def add_waiting(self, scene_id: str, render_id: str) -> None:
        self.r.sadd(P + f"scene:{scene_id}:waiting", render_id)

    def claim_waiting(self, scene_id: str, render_id: str) -> bool:
        """True for exactly one caller: whoever takes the render off the waiting set enqueues it."""
        return bool(self.r.srem(P + f"scene:{scene_id}:waiting", render_id))

    def waiting(self, scene_id: str) -> list[str]:
        return [x.decode() for x in self.r.smembers(P + f"scene:{scene_id}:waiting")]

    # -- idempotency ---------------------------------------------------------------------------------------
    def idempotency_claim(self, tenant: str, key: str, fingerprint: str, pending_ttl_s: int = 120) -> dict | None:
        """None if this key is new (now claimed); else the stored {fingerprint, id} (id None while pending).
        A claim whose request died unfinished lapses after `pending_ttl_s`."""
        k = _idem_key(tenant, key)
        if self.r.set(k, json.dumps({"fingerprint": fingerprint, "id": None}), nx=True, ex=pending_ttl_s):
            return None
        return self.idempotency_peek(tenant, key)

    def idempotency_peek(self, tenant: str, key: str) -> dict | None:
        raw = self.r.get(_idem_key(tenant, key))
        return json.loads(raw) if raw else None

    def idempotency_store(self, tenant: str, key: str, fingerprint: str, rid: str, ttl_s: int = 86400) -> None:
        k = _idem_key(tenant, key)
        self.r.set(k, json.dumps({"fingerprint": fingerprint, "id": rid}), ex=ttl_s)

    def idempotency_release(self, tenant: str, key: str) -> None:
        self.r.delete(_idem_key(tenant, key))

    def authorize(self, secret: str | None = None, *, session: str | None = None, client: str = "",
                  max_failures: int = 1 << 30, window_s: int = 60) -> tuple[dict | None, int, int]:
        """A request's key record (from its secret, or from a page session's token) and its place in the key's
        rate window, in one round trip: (the record or None, requests so far, seconds until the window
        resets). An unknown key counts as a failure of `client` (its address); past `max_failures` in a
        window_s (a sliding one) every attempt from it raises AuthThrottled, the key unchecked."""
        now = time.time()
        window = int(now // window_s)
        if session is not None:
            keys, head = [_session_key(hash_key(session)), P + "keys"], "session"
        else:
            keys, head = [P + "keys"], hash_key(secret)
        found = self.r.eval(_AUTHORIZE, len(keys), *keys, head, window, window_s + 5, client, max_failures,
                            repr(now), window_s, secrets.token_hex(8))
        if found and found[0] == b"throttled":
            raise AuthThrottled(max(1, math.ceil(float(found[1]) + window_s - now)))
        reset = int(window_s - now % window_s) + 1
        if not found:
            return None, 0, reset
        key_hash, raw, n = found[0].decode(), found[1], int(found[2])
        return json.loads(raw) | {"hash": key_hash}, n, reset

    # -- webhooks ------------------------------------------------------------------------------------------
    def _notify(self, rec: dict) -> None:
        if rec.get("webhook_url"):
            webhooks.enqueue(self.r, rec["webhook_url"], rec["tenant"], event_payload(rec))


def event_payload(rec: dict) -> dict:
    return {"event": f"{rec['kind']}.{rec['state']}", "id": rec["id"], "kind": rec["kind"], "state": rec["state"],
            "stage": rec.get("stage"), "error": rec.get("error"), "at": rec["updated_at"]}
