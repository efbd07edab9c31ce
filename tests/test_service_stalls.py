"""No client can stall the API (issue 36), against a real stack: connections that hold file descriptors without
a request, bodies of many small keys, and bodies and uploads dripped a byte at a time. Throughout, /healthz is
asked from an address of its own (as a load balancer's checks come) and must answer at once."""
from __future__ import annotations

import json
import re
import select
import socket
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.stack import Stack

pytestmark = [pytest.mark.service, pytest.mark.timed]

HEAD_TIMEOUT_S = 2.0
STALL_S = 1.5
BODY_DEADLINE_S = 4.0
PER_CLIENT = 40
API_FDS = 1024  # the API process's fd limit here: 1,000 held connections would exhaust it without the caps
HEALTH_FROM = "127.0.0.2"  # every 127/8 address is loopback: the checker is another "host" than the clients
SCENE = "/v1/scenes/scn_0000000000000000/renders"
AUTH_FAILURES = 40  # per address and minute (the keyless flood below makes 30 from 127.0.0.1)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("stalls"), api_fds=API_FDS, BULLETTIME_MAX_ACTIVE_JOBS="1",
              BULLETTIME_HEAD_TIMEOUT_S=str(HEAD_TIMEOUT_S), BULLETTIME_BODY_STALL_S=str(STALL_S),
              BULLETTIME_BODY_DEADLINE_S=str(BODY_DEADLINE_S), BULLETTIME_MAX_CONNECTIONS_PER_CLIENT=str(PER_CLIENT),
              BULLETTIME_UPLOAD_GRACE_S="2", BULLETTIME_UPLOAD_MIN_BYTES_PER_S="2000",
              BULLETTIME_RATE_LIMIT_PER_MINUTE="100000", BULLETTIME_AUTH_FAILURES_PER_MINUTE=str(AUTH_FAILURES))
    yield s
    s.close()


PROBE = """
import sys, time, httpx
url, source = sys.argv[1], sys.argv[2]
c = httpx.Client(transport=httpx.HTTPTransport(local_address=source), timeout=10, headers={"Connection": "close"})
while True:
    t = time.perf_counter()
    try:
        ok = c.get(url + "/healthz").status_code == 200  # a new connection each time
    except httpx.HTTPError:
        ok = False
    print(time.perf_counter() - t if ok else "inf", flush=True)
    time.sleep(0.05)
"""


class Health:
    """/healthz asked every 50 ms from HEALTH_FROM by a process of its own (the test's threads would hold its
    GIL), each on a new connection (`Connection: close`); the seconds each took (a refused or failed one counts
    as infinity)."""

    def __init__(self, url: str):
        self.url, self.times = url, []

    def __enter__(self):
        self._proc = subprocess.Popen([sys.executable, "-c", PROBE, self.url, HEALTH_FROM], stdout=subprocess.PIPE,
                                      text=True)
        self._proc.stdout.readline()  # it is asking before the load starts
        return self

    def __exit__(self, *exc):
        self._proc.terminate()
        out, _ = self._proc.communicate(timeout=30)
        self.times = [float(x) for x in out.split()]  # the first one, before the load, left out

    def check(self, what: str) -> None:
        assert len(self.times) >= 5, what
        ms = sorted(1000 * t for t in self.times)
        median, p90 = statistics.median(ms), ms[int(0.9 * (len(ms) - 1))]
        print(f"/healthz while {what}: {len(ms)} asked, median {median:.1f} ms, p90 {p90:.1f} ms, max {ms[-1]:.1f} ms")
        assert ms[-1] < 1000 and median < 100 and p90 < 100, (what, ms)


def _connect(port: int, source: str) -> socket.socket:
    s = socket.socket()
    s.bind((source, 0))
    s.settimeout(30)
    s.connect(("127.0.0.1", port))
    return s


RESET = b"(reset)"


def _answer(s: socket.socket) -> bytes:
    """What the server sent before closing (b"" if it closed without a word, RESET if the connection was reset)."""
    out = b""
    try:
        while chunk := s.recv(4096):
            out += chunk
    except ConnectionResetError:
        return RESET
    return out


def test_json_shape_is_counted_across_chunks():
    from service.body_limit import JsonShape

    whole = JsonShape()
    whole.feed(b'{"a": [1, {"b": 2}], "c": {"d": [[3]]}}')
    assert (whole.keys, whole.depth) == (4, 4)
    split = JsonShape()
    for part in (b'{"a', b'": [1, {"b"', b': 2}], "c": {"d": [', b"[3]]}}"):  # a pair and a level across chunks
        split.feed(part)
    assert (split.keys, split.depth) == (4, 4)
    empty = JsonShape()
    empty.feed(b"")
    assert (empty.keys, empty.depth) == (0, 0)


def test_head_size_is_counted_across_chunks():
    from service.connections import HeadSize

    h = HeadSize(max_line=20, max_head=50)
    assert h.feed(b"GET / HTTP/1.1\r\nHost: x\r") == 24  # a 16-byte line and 8 bytes of the next
    assert h.feed(b"\n\r\nBODY") == 3  # the blank line split across chunks; the body is not the head's
    h.reset()
    assert h.feed(b"GET / HTTP/1.1\r\nX-A: ") == 21 and h.feed(b"1234567890123456") is None  # its line at 21
    h.reset()
    assert h.feed(b"GET / HTTP/1.1\r\nX-A: 1\r\nX-B: 1\r\nX-C: 1\r\nX-D: 1\r\n") == 48
    assert h.feed(b"X-E: 1\r\n") is None  # every line short, the head 56 bytes
    h.reset()
    assert h.feed(b"GET / HTTP/1.1\r\nX-Long: " + b"a" * 30 + b"\r\nX-B: 1\r\n") is None  # a long line inside
    h.reset()
    assert h.feed(b"GET /" + b"u" * 30 + b" HTTP/1.1\r\n") == 46  # the request line: bounded by the head's cap


def _rss_mb(pid: int) -> float:
    status = open(f"/proc/{pid}/status").read()
    return int(status.split("VmRSS:")[1].split()[0]) / 1024


def _send_head(port: int, head: bytes) -> tuple[bytes, int]:
    """Send a request line, `head` in 64 KiB pieces and the blank line: (the answer, the bytes of `head` sent
    before the server closed)."""
    s = _connect(port, "127.0.0.1")
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    sent = 0
    try:
        for k in range(0, len(head), 1 << 16):
            s.sendall(head[k:k + (1 << 16)])
            sent += min(1 << 16, len(head) - k)
        s.sendall(b"\r\n\r\n")
    except OSError:  # refused and closed while sending
        pass
    answer = _answer(s)
    s.close()
    return answer, sent


def test_one_huge_header_is_refused_before_it_is_read(stack):
    """8 request heads at once, each with a 64 MB header line, no key needed, and one of many short lines past
    64 KB: each answered 431 once past its cap (16 KB a line), long before the 64 MB are sent, while /healthz
    answers at once (8 such heads once took it past 10 s); a head under both caps is served."""
    huge, many = b"X-Long: " + b"a" * 64_000_000, b"".join(b"X-Many-%06d: %s\r\n" % (k, b"b" * 80) for k in range(700))
    rss_before = _rss_mb(stack.api.pid)
    with Health(stack.url) as health, ThreadPoolExecutor(9) as pool:
        t0 = time.monotonic()
        answers = list(pool.map(lambda head: _send_head(stack.port, head), [huge] * 8 + [many]))
        time.sleep(max(1.0 - (time.monotonic() - t0), 0))  # /healthz asked often enough to judge
    health.check("8 heads with a 64 MB header line and a 77 KB head were sent")
    for answer, sent in answers:
        assert answer.startswith(b"HTTP/1.1 431") and b"headers_too_large" in answer, answer[:200]
    grown = _rss_mb(stack.api.pid) - rss_before
    print(f"the API process grew {grown:.0f} MB while 8 x 64 MB header lines came")
    assert grown < 100, grown  # what came past the cap was dropped, not buffered (it once grew 560 MB)
    with httpx.Client(base_url=stack.url) as c:
        assert c.get("/healthz", headers={"X-Fine": "c" * 8000}).status_code == 200


def test_held_connections_neither_exhaust_the_server_nor_stay(stack):
    """1,000 connections from 10 addresses that send nothing, half a head, or a header line every 0.5 s: the
    ones over an address's cap are refused at once (503), the rest get a 408 within the head deadline, and
    /healthz answers throughout; without the caps the API's 1,024 fds ran out (and /healthz with them)."""
    sources = [f"127.0.1.{k}" for k in range(1, 11)]
    socks, refused = [], 0
    with Health(stack.url) as health:
        for k in range(1000):
            s = _connect(stack.port, sources[k % len(sources)])
            kind = k % 3
            if kind == 1:
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never the blank line
            elif kind == 2:
                s.sendall(b"GET /healthz HTTP/1.1\r\n")  # then a header line every 0.5 s
            socks.append((s, kind))
        dripping = [s for s, kind in socks if kind == 2]
        drip_until = time.monotonic() + 3 * HEAD_TIMEOUT_S
        while time.monotonic() < drip_until and dripping:
            answered = set(select.select(dripping, [], [], 0)[0])  # writing after the answer would reset it
            dripping = [s for s in dripping if s not in answered]
            for s in list(dripping):
                try:
                    s.sendall(b"X-Drip: 1\r\n")
                except OSError:  # refused and reset before its answer showed
                    dripping.remove(s)
            time.sleep(0.5)
        answers = [_answer(s) for s, _ in socks]
    for s, _ in socks:
        s.close()
    health.check("1,000 connections were held open")
    # a refused client that sent its half head after the 503 and the close gets a reset in its place
    refused = sum(a.startswith(b"HTTP/1.1 503") or a is RESET for a in answers)
    timed_out = sum(a.startswith(b"HTTP/1.1 408") for a in answers)
    assert refused == 1000 - PER_CLIENT * len(sources) and timed_out == PER_CLIENT * len(sources), (refused, timed_out)
    assert b"too_many_connections" in next(a for a in answers if a.startswith(b"HTTP/1.1 503"))
    log = stack.log("api")
    assert "Too many open files" not in log and log.count("refused") < 10  # once per interval, not per connection
    spans = [float(x) for x in re.findall(r"refused \d+ connection\(s\) over the limits over (\d+) s", log)]
    assert spans and max(spans) <= 60, spans  # the seconds the refusals came over, not since the process began


def test_malformed_requests_are_logged_once_an_interval(stack):
    """300 requests no parser can read: each answered 400, and the log has a line an interval saying how many
    (it once had one line a request: 30,000 in 15 s)."""
    before = (stack.root / "api.log").read_text(errors="replace").count("malformed HTTP request")
    for _ in range(300):
        s = _connect(stack.port, "127.0.0.1")
        s.sendall(b"\x16\x03\x01 not http at all\r\n\r\n")
        assert _answer(s).startswith(b"HTTP/1.1 400")
        s.close()
    time.sleep(0.5)
    log = (stack.root / "api.log").read_text(errors="replace")
    assert "Invalid HTTP request received" not in log
    counted = [int(n) for n in re.findall(r"(\d+) malformed HTTP request\(s\) answered 400", log)]
    assert 1 <= len(counted) - before <= 3 and sum(counted) <= 300, counted


def test_big_bodies_of_small_keys_are_refused_before_parsing(stack):
    """20 clients sending 3 bodies each of 4 MB of unknown keys, with a key and without: refused at once, on the
    bytes (422) or on the missing key (401, before a byte of the body is read)."""
    key, _ = stack.create_key("keys-flood")
    body = json.dumps({f"k{i}": 0 for i in range(300_000)}).encode()  # 4.09 MB, under the 4 MiB cap
    assert 4_000_000 < len(body) < 4 * 1024**2

    def post(k: int) -> list[int]:
        headers = {"Content-Type": "application/json", **({"X-API-Key": key} if k % 2 else {})}
        with httpx.Client(base_url=stack.url, timeout=60) as c:
            return [c.post(SCENE, content=body, headers=headers).status_code for _ in range(3)]

    with Health(stack.url) as health, ThreadPoolExecutor(20) as pool:
        codes = [c for cs in pool.map(post, range(20)) for c in cs]
    health.check("20 clients sent 4 MB bodies of small keys")
    assert sorted(set(codes)) == [401, 422] and codes.count(401) == 30, codes
    with httpx.Client(base_url=stack.url, headers={"X-API-Key": key}) as c:
        r = c.post(SCENE, content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and "at most 50000 keys" in r.json()["error"]["message"]


def _drip(port: int, head: bytes, piece: bytes, every_s: float, seconds: float) -> tuple[bytes, float]:
    """Send `head`, then `piece` every `every_s` until the server answers or `seconds` pass: (answer, when)."""
    s = _connect(port, "127.0.0.1")
    t0 = time.monotonic()
    s.sendall(head)
    s.settimeout(every_s)
    out = b""
    while time.monotonic() - t0 < seconds:
        try:
            chunk = s.recv(4096)
            if not chunk:
                break
            out += chunk
            if b"\r\n\r\n" in out:  # answered: the rest of it, to the close
                when = time.monotonic() - t0
                s.settimeout(10)
                while chunk := s.recv(4096):
                    out += chunk
                s.close()
                return out, when
        except TimeoutError:
            try:
                s.sendall(piece)
            except OSError:
                break
    s.close()
    return out, time.monotonic() - t0


def test_a_dripped_body_is_cut_at_its_deadline(stack):
    """A JSON body a byte every 0.5 s never stalls for STALL_S, but is not whole by BODY_DEADLINE_S: 408."""
    key, _ = stack.create_key("dripper")
    head = (f"POST {SCENE} HTTP/1.1\r\nHost: x\r\nX-API-Key: {key}\r\nContent-Type: application/json\r\n"
            "Content-Length: 1000\r\n\r\n").encode()
    answer, after = _drip(stack.port, head, b" ", 0.5, 5 * BODY_DEADLINE_S)
    assert answer.startswith(b"HTTP/1.1 408") and b"not whole" in answer, answer
    assert BODY_DEADLINE_S <= after < BODY_DEADLINE_S + 2 * STALL_S


def test_a_dripped_upload_is_cut_and_gives_its_slot_back(stack, small_clip):
    """An upload arriving at 20 bytes a second holds the tenant's one job slot (GET /v1/usage says so) until it
    is cut once past its grace (408); then the slot is free for the next upload."""
    key, _ = stack.create_key("slow-uploader")
    head = (f"POST /v1/scenes HTTP/1.1\r\nHost: x\r\nX-API-Key: {key}\r\nContent-Type: video/mp4\r\n"
            f"Content-Length: {small_clip.stat().st_size}\r\n\r\n").encode()
    with ThreadPoolExecutor(1) as pool, httpx.Client(base_url=stack.url, headers={"X-API-Key": key}) as c:
        dripping = pool.submit(_drip, stack.port, head, b"\0" * 10, 0.5, 60)
        time.sleep(1.0)
        usage = c.get("/v1/usage").json()
        assert (usage["active_jobs"], usage["requests_under_way"], usage["max_active_jobs"]) == (1, 1, 1), usage
        assert c.post("/v1/scenes", content=b"\0" * 100, headers={"Content-Type": "video/mp4"}).status_code == 429
        answer, _ = dripping.result()
    assert answer.startswith(b"HTTP/1.1 408") and b"bytes a second" in answer, answer
    with httpx.Client(base_url=stack.url, headers={"X-API-Key": key}, timeout=60) as c:
        assert c.get("/v1/usage").json()["active_jobs"] == 0
        r = c.post("/v1/scenes", content=small_clip.read_bytes(), headers={"Content-Type": "video/mp4"})
        assert r.status_code == 202, r.text


def test_failed_authentication_is_throttled_per_address(stack):
    """Past AUTH_FAILURES unknown keys in a minute from one address, every request from it is a 429 with
    Retry-After, a valid key's too (unchecked); other addresses are not affected."""
    key, _ = stack.create_key("throttled-neighbour")
    guesser = httpx.Client(base_url=stack.url, transport=httpx.HTTPTransport(local_address="127.0.0.3"))
    with guesser:
        codes = [guesser.get("/v1/scenes", headers={"X-API-Key": f"bt_guess{k}"}).status_code
                 for k in range(AUTH_FAILURES + 5)]
        assert codes[:AUTH_FAILURES] == [401] * AUTH_FAILURES and set(codes[AUTH_FAILURES:]) == {429}, codes
        r = guesser.get("/v1/scenes", headers={"X-API-Key": key})
        assert r.status_code == 429 and r.json()["error"]["code"] == "too_many_failed_attempts"
        assert 0 < int(r.headers["retry-after"]) <= 61
    with httpx.Client(base_url=stack.url, headers={"X-API-Key": key}) as c:
        assert c.get("/v1/scenes").status_code == 200


def test_failed_authentication_window_slides(stack):
    """The failures are counted over the last window, not per fixed window: a burst just before a window boundary
    still throttles just after it (a fixed minute let a guesser make twice the limit in a few seconds), and the
    address is let in again once its oldest failure is a window old."""
    from worker.records import AuthThrottled, Records

    records, window_s, limit, client = Records(stack.conn), 2, 5, "198.51.100.7"
    while time.time() % window_s < window_s - 0.6:  # start the burst in the last 0.6 s of a fixed window
        time.sleep(0.05)
    started = time.time()
    for k in range(limit):
        assert records.authorize(f"bt_guess{k}", client=client, max_failures=limit, window_s=window_s)[0] is None
    time.sleep(max(0.0, window_s - started % window_s) + 0.2)  # past the boundary
    with pytest.raises(AuthThrottled) as throttled:
        records.authorize("bt_guess", client=client, max_failures=limit, window_s=window_s)
    assert 1 <= throttled.value.reset_s <= window_s
    time.sleep(max(0.0, started + window_s + 0.3 - time.time()))
    assert records.authorize("bt_guess", client=client, max_failures=limit, window_s=window_s)[0] is None


def test_a_forwarded_for_header_is_not_believed_by_default(stack):
    """No proxy is trusted unless BULLETTIME_TRUSTED_PROXIES names it: a guesser on the server's own host
    (127.0.0.1, which uvicorn trusts by default) rotating X-Forwarded-For is still one address, and throttled.
    (Last in the module: 127.0.0.1 stays throttled for a minute after it.)"""
    with httpx.Client(base_url=stack.url) as guesser:
        codes = [guesser.get("/v1/scenes", headers={"X-API-Key": f"bt_rotating{k}",
                                                     "X-Forwarded-For": f"203.0.113.{k % 250 + 1}"}).status_code
                 for k in range(AUTH_FAILURES + 5)]
    assert codes.count(401) <= AUTH_FAILURES and codes[-5:] == [429] * 5, codes
