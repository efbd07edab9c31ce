"""The HTTP API against a real stack (redis-server, uvicorn, no workers: jobs stay queued): auth, tenant
isolation, bad inputs with their codes, idempotency, paging, cancel, delete and the per-key limits."""
from __future__ import annotations

import json
import socket
import subprocess
import time
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor

import httpx
import imageio_ffmpeg
import pytest
from rq import Queue
from rq.job import Job, JobStatus

from tests.stack import ROOT, Stack, upload
from worker.keyspace import PREFIX
from worker.records import hash_key

pytestmark = pytest.mark.service
STALL_S = 1.5  # the stack's body stall timeout (20 s by default)
EIGHT_FRAMES = [{"file_path": f"frames/{k:05d}.png", "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                        [0, 0, 0, 1]]} for k in range(8)]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("api"), BULLETTIME_MAX_UPLOAD_BYTES=str(2_000_000),
              BULLETTIME_MAX_ACTIVE_JOBS="100", BULLETTIME_RATE_LIMIT_PER_MINUTE="10000",
              BULLETTIME_BODY_STALL_S=str(STALL_S))
    yield s
    s.close()


@pytest.fixture(scope="module")
def keys(stack):
    return {t: stack.create_key(f"key-{t}", tenant=t)[0] for t in ("a", "b")}


def error(resp, status: int, code: str) -> dict:
    assert resp.status_code == status, resp.text
    body = resp.json()["error"]
    assert body["code"] == code, body
    assert len(body["message"]) > 20  # a sentence a person can act on
    return body


def test_health_needs_no_key(stack):
    with stack.client(None) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        r = c.get("/readyz").json()
        assert r["status"] == "ready" and r["checks"]["redis"] == "ok" and r["checks"]["workers"] == 0
        assert "/v1/scenes" in c.get("/openapi.json").json()["paths"]
        assert c.get("/docs").status_code == 200


def test_auth(stack, keys):
    with stack.client(None) as c:
        missing = error(c.get("/v1/scenes"), 401, "missing_api_key")["message"]
        wrong = error(c.get("/v1/scenes", headers={"X-API-Key": "bt_wrong"}), 401, "invalid_api_key")["message"]
        # words for a studio's user, who has no shell on the server: no markdown, and who to ask
        assert "`" not in missing + wrong and "administrator" in missing and "administrator" in wrong
        assert c.get("/v1/scenes", headers={"Authorization": f"Bearer {keys['a']}"}).status_code == 200
    # keys are stored hashed: the secret itself is nowhere in Redis
    dump = b"".join(stack.conn.dump(k) or b"" for k in stack.conn.keys(PREFIX + "key*"))
    assert keys["a"].encode() not in dump and len(dump) > 0
    # a key never joins an existing tenant (and sees its scenes) unless told to
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "a"], env=stack.env, cwd=ROOT,
                       capture_output=True, text=True, check=False)
    assert r.returncode == 2 and "--tenant a" in r.stderr
    secret, _ = stack.create_key("to-revoke")
    with stack.client(secret) as c:
        assert c.get("/v1/scenes").status_code == 200
        subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "revoke", "to-revoke"], env=stack.env,
                       cwd=ROOT, check=True, capture_output=True)
        error(c.get("/v1/scenes"), 401, "invalid_api_key")


def test_session_cookie_is_for_reads_only(stack, keys):
    """POST /v1/session checks the key and sets the page's media cookie: HttpOnly, SameSite=Strict, read-only,
    holding a session token (never the key), which sign-out and revoking the key end on the server."""
    with stack.client(None) as c:
        error(c.post("/v1/session", headers={"X-API-Key": "bt_wrong"}), 401, "invalid_api_key")
        assert "bt_session" not in c.cookies
        r = c.post("/v1/session", headers={"X-API-Key": keys["a"]})
        assert r.status_code == 200 and r.json() == {"tenant": "a", "key_name": "key-a"}
        cookie = r.headers["set-cookie"].lower()
        assert "httponly" in cookie and "samesite=strict" in cookie and "path=/v1" in cookie
        token = c.cookies["bt_session"]
        assert keys["a"] not in r.headers["set-cookie"] and token.startswith("bts_")
        assert c.get("/v1/scenes").status_code == 200  # the cookie alone is enough to read
        head = c.head("/v1/scenes")  # the GET routes answer HEAD: headers, no body
        assert head.status_code == 200 and head.content == b"" and head.headers["content-type"] == "application/json"
        error(c.post("/v1/scenes", content=b"x"), 401, "missing_api_key")  # ... but never to write
        out = c.delete("/v1/session")
        assert out.status_code == 204
        gone = out.headers["set-cookie"].lower()  # deleted with the attributes it was set with
        assert "max-age=0" in gone and "samesite=strict" in gone and "httponly" in gone and "path=/v1" in gone
        error(c.get("/v1/scenes"), 401, "missing_api_key")
    for stale in (token, keys["a"]):  # the old token, ended on the server; a key is no session token
        with httpx.Client(base_url=stack.url, cookies={"bt_session": stale}) as c:
            error(c.get("/v1/scenes"), 401, "session_expired")
    key, _ = stack.create_key("session-revoked", tenant="a")
    with stack.client(None) as c:
        assert c.post("/v1/session", headers={"X-API-Key": key}).status_code == 200
        assert c.get("/v1/scenes").status_code == 200
        sessions = stack.conn.smembers(f"{PREFIX}keysessions:{hash_key(key)}")
        assert len(sessions) == 1
        subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "revoke", "session-revoked"], env=stack.env,
                       cwd=ROOT, check=True, capture_output=True)
        error(c.get("/v1/scenes"), 401, "session_expired")
        assert not any(stack.conn.exists(PREFIX.encode() + b"session:" + h) for h in sessions)  # gone from Redis too


def test_the_page_and_its_files_are_served(stack):
    with stack.client(None) as c:
        page = c.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "script-src 'self'" in page.headers["content-security-policy"]
        for src in ("/web/app.js", "/web/style.css"):
            assert src in page.text and c.get(src).status_code == 200
        icon = c.get("/favicon.ico")  # browsers ask for it unprompted: not a 404 in every log
        assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
        assert icon.text.startswith("<svg") and 'rel="icon"' in page.text
        js = c.get("/web/designer.js").text
        vendored = js.split("from './vendor/", 1)[1].split("'", 1)[0]
        three = c.get(f"/web/vendor/{vendored}")
        assert three.status_code == 200 and "Three.js Authors" in three.text[:200]
        assert "javascript" in three.headers["content-type"]
        error(c.get("/web/nothing.js"), 404, "not_found")


def test_bad_uploads(stack, keys, small_clip, tmp_path):
    with stack.client(keys["a"]) as c:
        readme = ROOT / "README.md"
        error(upload(c, readme), 415, "not_a_video")
        error(c.post("/v1/scenes", content=b""), 400, "empty_upload")
        cut = tmp_path / "cut.mp4"
        cut.write_bytes(small_clip.read_bytes()[: small_clip.stat().st_size * 3 // 4])
        err = error(upload(c, cut), 400, "unreadable_video")
        assert "truncated" in err["message"]
        assert small_clip.read_bytes().find(b"moov") < small_clip.read_bytes().find(b"mdat")
        for missing in (1, 100, 2000):  # moov-first and short of its last bytes: its packets still copy cleanly
            cut.write_bytes(small_clip.read_bytes()[:-missing])
            error(upload(c, cut), 400, "unreadable_video")
        audio = tmp_path / "audio.mp4"
        subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-f", "lavfi", "-i",
                        "sine=frequency=440:duration=1", "-c:a", "aac", str(audio)], check=True)
        err = error(upload(c, audio), 400, "no_video_stream")
        assert "no video stream" in err["message"] and "Invalid argument" not in err["message"]
        big = tmp_path / "big.mp4"
        big.write_bytes(small_clip.read_bytes() + bytes(2_000_000))
        error(upload(c, big), 413, "upload_too_large")

        def chunks():  # no Content-Length: the limit holds while the body streams in
            for _ in range(40):
                yield bytes(100_000)
        error(c.post("/v1/scenes", content=chunks()), 413, "upload_too_large")
        body = error(c.post("/v1/scenes?fps=-2", content=small_clip.read_bytes()), 422, "invalid_request")
        assert body["field"] == "fps"
        body = error(c.post("/v1/scenes?start=4&end=2", content=small_clip.read_bytes()), 422, "invalid_request")
        assert "end" in body["message"]
        for q in ("start=inf", "end=inf", "train_minutes=nan", "fps=-inf"):  # not stored as null
            body = error(c.post(f"/v1/scenes?{q}", content=small_clip.read_bytes()), 422, "invalid_request")
            assert body["field"] == q.split("=")[0], body
        for box, says in (("1,0.5,0.2,0.4,0.9", "x0 < x1"), ("1,0.1,0.2", "not five numbers"),
                          ("1,0.1,0.2,0.5,inf", "not five numbers")):
            body = error(c.post("/v1/scenes", params={"subject_box": box}, content=small_clip.read_bytes()), 422,
                         "invalid_request")
            assert body["field"] == "subject_box" and says in body["message"] and "TIME,X0,Y0,X1,Y1" in body["message"]
        body = error(c.post("/v1/scenes?config=loss.dy=nan", content=small_clip.read_bytes()), 422, "invalid_request")
        assert body["field"] == "config" and "finite" in body["message"]
        body = error(c.post("/v1/scenes?config=loss.nope=1", content=small_clip.read_bytes()), 422, "invalid_request")
        assert body["field"] == "config" and "loss.nope" in body["message"]
        for override, says in (("train.checkpoint_every=0", "between 1 and"), ("train.rays=1000000000", "65536"),
                               ("model.static.width=100000000", "between 4 and 1024")):
            body = error(c.post(f"/v1/scenes?config={override}", content=small_clip.read_bytes()), 422,
                         "invalid_request")
            assert body["field"] == "config" and says in body["message"], body
        # a webhook may not point the server at its own network (unless BULLETTIME_ALLOW_PRIVATE_WEBHOOKS)
        for url in ("http://127.0.0.1:6379/", "http://169.254.169.254/latest", "ftp://example.com/"):
            body = error(c.post("/v1/scenes", params={"webhook_url": url}, content=small_clip.read_bytes()), 422,
                         "invalid_request")
            assert body["field"] == "webhook_url"
        assert c.get("/v1/scenes").json()["items"] == []  # nothing was created by any of these
    assert not list((stack.storage / "tmp").glob("*"))  # and no partial upload is left behind


@pytest.fixture(scope="module")
def scene(stack, keys, small_clip):
    with stack.client(keys["a"]) as c:
        r = upload(c, small_clip, name="mine", train_steps=5)
        assert r.status_code == 202, r.text
        assert r.headers["location"] == f"/v1/scenes/{r.json()['id']}"
        return r.json()


def test_create_queues_prepare_and_keeps_the_upload(stack, scene, small_clip):
    assert scene["state"] == "queued" and scene["stage"] == "prepare"
    assert scene["options"]["train_steps"] == 5 and scene["input"]["bytes"] == small_clip.stat().st_size
    kept = stack.storage / "scenes" / scene["id"] / "upload" / "clip.mp4"
    assert kept.read_bytes() == small_clip.read_bytes()
    job = Job.fetch(f"prepare-{scene['id']}", connection=stack.conn)
    assert job.get_status() == JobStatus.QUEUED and job.origin == "cpu"
    assert job.func_name == "worker.jobs.prepare_job"


def test_the_training_config_is_resolved_once_at_upload(stack, keys, small_clip):
    """The record holds the whole config the worker trains: the preset named, the server's checkpoint interval,
    the overrides (the worker no longer rebuilds it from the raw options)."""
    from worker.records import Records
    from worker.settings import Settings

    with stack.client(keys["b"]) as c:
        r = upload(c, small_clip, preset="nsff-fast", config=["loss.dy=0.02", "train.rays=128"])
        assert r.status_code == 202, r.text
        try:
            cfg = Records(stack.conn).get("scene", r.json()["id"])["train_config"]
            assert cfg["preset"] == "nsff-fast" and cfg["loss"]["dy"] == 0.02 and cfg["train"]["rays"] == 128
            assert cfg["train"]["checkpoint_every"] == Settings().checkpoint_every
            assert cfg["model"]["static"]["encoding"] == "planes"  # the preset's own value, resolved
            assert "train_config" not in r.json()  # the API shows the options as given, not the resolved blob
        finally:
            assert c.delete(f"/v1/scenes/{r.json()['id']}").status_code == 204


def test_tenant_isolation(stack, keys, scene):
    sid = scene["id"]
    with stack.client(keys["b"]) as b:
        error(b.get(f"/v1/scenes/{sid}"), 404, "not_found")
        assert b.get("/v1/scenes").json()["items"] == []
        error(b.get(f"/v1/scenes/{sid}/renders"), 404, "not_found")
        error(b.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet"}}), 404, "not_found")
        error(b.get(f"/v1/scenes/{sid}/cameras"), 404, "not_found")
        error(b.post(f"/v1/scenes/{sid}/cancel"), 404, "not_found")
        error(b.delete(f"/v1/scenes/{sid}"), 404, "not_found")
    with stack.client(keys["a"]) as a:
        assert a.get(f"/v1/scenes/{sid}").json()["state"] == "queued"  # untouched by b
        assert [s["id"] for s in a.get("/v1/scenes").json()["items"]] == [sid]


def test_unknown_ids_and_unready_files(stack, keys, scene, small_clip):
    with stack.client(keys["a"]) as c:
        error(c.get("/v2/scenes"), 404, "not_found")  # the same error shape off the routes too
        error(c.put("/v1/scenes"), 405, "method_not_allowed")
        error(c.get("/v1/scenes/scn_0000000000000000"), 404, "not_found")
        error(c.get("/v1/renders/rnd_0000000000000000"), 404, "not_found")
        error(c.get("/v1/renders/rnd_0000000000000000/video.mp4"), 404, "not_found")
        error(c.get(f"/v1/scenes/{scene['id']}/cameras"), 409, "scene_not_prepared")
        error(c.get(f"/v1/scenes/{scene['id']}/preview.png"), 404, "no_preview")
        # a preview the record names but the storage no longer holds (its run moved aside for a retry): the
        # same 404, not an empty 200
        from worker.records import Records

        records = Records(stack.conn)
        records.transition("scene", scene["id"], preview=f"scenes/{scene['id']}/run/previews/latest.png")
        try:
            error(c.get(f"/v1/scenes/{scene['id']}/preview.png"), 404, "no_preview")
        finally:
            records.transition("scene", scene["id"], preview=None)

    # ids that name other Redis keys (a scene's render list, its waiting set, which exist once a render
    # waits on it): not found, not a 503, and the same for every tenant, so they tell nobody it exists
    key, _ = stack.create_key("id-prober")
    with stack.client(key) as c:
        sid = c.post("/v1/scenes", content=small_clip.read_bytes()).json()["id"]
        assert c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet"}}).status_code == 202
        for path in (f"/v1/scenes/{sid}:renders", f"/v1/scenes/{sid}:waiting", f"/v1/renders/{sid}",
                     "/v1/scenes/scn_00000000000000000", "/v1/scenes/SCN_0000000000000000"):
            error(c.get(path), 404, "not_found")
            error(c.delete(path), 404, "not_found")
        assert c.get(f"/v1/scenes/{sid}").status_code == 200  # and the connection still serves


BAD_PATHS = [
    ({"render_width": 64, "render_height": 36, "fps": 30}, "camera_path.camera_path"),
    ({"render_width": 64, "render_height": 36, "fps": 30, "camera_path": [
        {"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "fov": 50}]},
     "camera_path.camera_path[0].render_time"),
    ({"render_width": 64, "render_height": 36, "fps": 30, "camera_path": [
        {"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "fov": 50, "render_time": 1.5}]},
     "camera_path.camera_path[0].render_time"),
    ({"render_width": 64, "render_height": 36, "fps": 30, "camera_path": [
        {"camera_to_world": [1, 0, 0], "fov": 50, "render_time": 0.5}]}, "camera_path.camera_path[0].camera_to_world"),
    ({"render_width": -3, "render_height": 36, "fps": 30, "camera_path": []}, "camera_path.render_width"),
    ({"render_width": 64, "render_height": 35, "fps": 30, "camera_path": []}, "camera_path.render_height"),
]


@pytest.mark.parametrize("path,field", BAD_PATHS)
def test_bad_camera_paths_name_the_field(stack, keys, scene, path, field):
    with stack.client(keys["a"]) as c:
        body = error(c.post(f"/v1/scenes/{scene['id']}/renders", json={"camera_path": path}), 422,
                     "invalid_camera_path")
        assert body["field"] == field


def test_bad_render_requests(stack, keys, scene):
    url = f"/v1/scenes/{scene['id']}/renders"
    with stack.client(keys["a"]) as c:
        error(c.post(url, content=b"{not json", headers={"Content-Type": "application/json"}), 422, "invalid_request")
        preset = json.dumps({"preset": {"name": "bullet"}})
        for ctype in ("text/plain", "application/x-www-form-urlencoded"):  # said "Input should be a valid dictionary"
            body = error(c.post(url, content=preset, headers={"Content-Type": ctype}), 415, "unsupported_media_type")
            assert "Content-Type: application/json" in body["message"] and ctype in body["message"]
        error(c.post(url, json={}), 422, "invalid_request")  # neither a path nor a preset
        error(c.post(url, json={"preset": {"name": "bullet"}, "camera_path": {}}), 422, "invalid_request")
        body = error(c.post(url, json={"preset": {"name": "orbit"}}), 422, "invalid_request")
        assert body["field"] == "preset.name"
        body = error(c.post(url, json={"preset": {"name": "bullet", "frames": 0}}), 422, "invalid_request")
        assert body["field"] == "preset.frames"
        body = error(c.post(url, json={"preset": {"name": "bullet", "width": 97}}), 422, "invalid_request")
        assert body["field"] == "preset.width" and "multiple of 2" in body["message"]
        body = error(c.post(url, json={"preset": {"name": "bullet"}, "samples": 2}), 422, "invalid_request")
        assert body["field"] == "samples" and "4" in body["message"]
        for bad in ("NaN", "Infinity"):  # JSON has no such numbers, but Python's parser takes them
            body = error(c.post(url, content=f'{{"preset": {{"name": "bullet", "fps": {bad}}}}}',
                                headers={"Content-Type": "application/json"}), 422, "invalid_request")
            assert body["field"] == "preset.fps", body
        assert c.get(url).json()["items"] == []


def test_a_huge_json_body_is_refused_before_it_is_parsed(stack, keys, scene):
    """A 200,000-camera path (24 MB) is a 413 from its Content-Length, or as soon as a streamed body passes
    the limit: nothing parses it (the old API spent 3.4 s on 100,000 cameras and 43 s on a million)."""
    url = f"/v1/scenes/{scene['id']}/renders"
    cam = {"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "fov": 50, "render_time": 0.5}
    big = json.dumps({"camera_path": {"render_width": 64, "render_height": 36, "fps": 30,
                                      "camera_path": [cam] * 200_000}}).encode()
    assert len(big) > 20_000_000
    json_headers = {"Content-Type": "application/json"}
    with stack.client(keys["a"]) as c:
        t0 = time.monotonic()
        body = error(c.post(url, content=big, headers=json_headers), 413, "body_too_large")
        assert time.monotonic() - t0 < 5  # a generous bound: it answers before reading the body
        assert str(4 * 1024**2) in body["message"]

        def chunks(body):  # no Content-Length
            for k in range(0, len(body), 1_000_000):
                yield body[k:k + 1_000_000]
        # streamed, it is refused by its key count (counted on the bytes as they come) before it passes the size
        # cap; a body of few keys, by the cap
        err = error(c.post(url, content=chunks(big), headers=json_headers), 422, "invalid_request")
        assert "at most 50000 keys" in err["message"]
        few_keys = json.dumps({"camera_path": " " * 6_000_000}).encode()
        error(c.post(url, content=chunks(few_keys), headers=json_headers), 413, "body_too_large")
        assert c.get("/healthz").status_code == 200
        error(c.post(url, json={}), 422, "invalid_request")  # a body under the limit is validated as before
        for camera in (cam, {"fov": "wide"}):  # the count is checked before any camera is parsed
            path = {"render_width": 64, "render_height": 36, "fps": 30, "camera_path": [camera] * 3000}
            body = error(c.post(url, json={"camera_path": path}), 422, "invalid_camera_path")
            assert "3000 cameras" in body["message"] and "2000" in body["message"]
        assert c.get(url).json()["items"] == []


def _stalled_request(stack, path: str, key: str, content_type: str) -> tuple[float, bytes]:
    """Announce 5000 bytes, send 100 and wait: (seconds to the answer, the raw answer)."""
    with socket.create_connection(("127.0.0.1", stack.port), timeout=STALL_S + 10) as sock:
        sock.sendall(f"POST {path} HTTP/1.1\r\nHost: x\r\nX-API-Key: {key}\r\nContent-Type: {content_type}\r\n"
                     "Content-Length: 5000\r\n\r\n".encode() + b"{" * 100)
        t0, answer = time.monotonic(), b""
        while chunk := sock.recv(65536):  # the server closes the connection after its answer
            answer += chunk
        return time.monotonic() - t0, answer


def test_a_stalled_body_is_answered_408_and_frees_its_connection(stack, keys, scene):
    """A request that announces 5000 bytes and sends 100 used to hold its connection (and a shutdown) with no
    answer; now a body from which nothing arrives for the stall timeout is a 408, the clip upload's too, and
    the upload leaves no temp file."""
    for path, ctype in ((f"/v1/scenes/{scene['id']}/renders", "application/json"),
                        ("/v1/scenes", "video/mp4")):
        took, answer = _stalled_request(stack, path, keys["a"], ctype)
        head, _, body = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 408"), answer
        assert json.loads(body)["error"]["code"] == "body_stalled"
        assert STALL_S <= took < STALL_S + 5
    assert not list((stack.storage / "tmp").glob("*.upload"))
    with stack.client(keys["a"]) as c:  # a body that arrives whole is served as before
        assert c.post(f"/v1/scenes/{scene['id']}/renders", json={}).status_code == 422


def test_render_waits_for_training(stack, keys, scene):
    with stack.client(keys["a"]) as c:
        r = c.post(f"/v1/scenes/{scene['id']}/renders", json={"preset": {"name": "bullet", "frames": 4}})
        assert r.status_code == 202, r.text
        rec = r.json()
        assert rec["state"] == "queued" and rec["stage"] == "waiting_for_training" and rec["frames"] == 4
        assert Queue("gpu", connection=stack.conn).count == 0  # not on the queue before the scene is trained
        error(c.get(f"/v1/renders/{rec['id']}/video.mp4"), 409, "render_not_ready")
        assert c.delete(f"/v1/renders/{rec['id']}").status_code == 204
        error(c.get(f"/v1/renders/{rec['id']}"), 404, "not_found")


def test_idempotency_key(stack, keys, small_clip):
    with stack.client(keys["a"]) as c:
        first = c.post(
            "/v1/scenes?name=idem", content=small_clip.read_bytes(), headers={"Idempotency-Key": "k-1"})
        again = c.post("/v1/scenes?name=idem", content=small_clip.read_bytes(), headers={"Idempotency-Key": "k-1"})
        assert first.status_code == 202 and again.status_code == 200
        assert again.json()["id"] == first.json()["id"]
        error(c.post("/v1/scenes?name=other", content=small_clip.read_bytes(), headers={"Idempotency-Key": "k-1"}),
              422, "idempotency_key_reused")
        with stack.client(keys["b"]) as b:  # keys are per tenant
            other = b.post("/v1/scenes?name=idem", content=small_clip.read_bytes(), headers={"Idempotency-Key": "k-1"})
            assert other.status_code == 202 and other.json()["id"] != first.json()["id"]
        assert sum(s["name"] == "idem" for s in c.get("/v1/scenes?limit=100").json()["items"]) == 1


def test_paging(stack, small_clip):
    key, _ = stack.create_key("pager")
    with stack.client(key) as c:
        ids = [c.post("/v1/scenes", content=small_clip.read_bytes()).json()["id"] for _ in range(3)]
        p1 = c.get("/v1/scenes?limit=2").json()
        p2 = c.get(f"/v1/scenes?limit=2&cursor={p1['next_cursor']}").json()
        assert [s["id"] for s in p1["items"] + p2["items"]] == ids[::-1]  # newest first, each once
        assert p2["next_cursor"] is None
        error(c.get("/v1/scenes?cursor=abc"), 422, "invalid_request")
        error(c.get("/v1/scenes?limit=0"), 422, "invalid_request")


def test_cancel_and_delete_a_queued_scene(stack, small_clip):
    key, _ = stack.create_key("canceler")
    with stack.client(key) as c:
        sid = c.post("/v1/scenes", content=small_clip.read_bytes()).json()["id"]
        rid = c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "spiral", "frames": 3}}).json()["id"]
        assert c.get(f"/v1/scenes/{sid}").json()["progress"]["message"].startswith("queued: waiting for a free worker")
        rec = c.post(f"/v1/scenes/{sid}/cancel").json()
        assert rec["state"] == "canceled" and rec["error"]["message"].startswith("canceled at your request")
        assert Job.fetch(f"prepare-{sid}", connection=stack.conn).get_status() == JobStatus.CANCELED
        assert c.get(f"/v1/renders/{rid}").json()["state"] == "canceled"  # its waiting render goes with it
        error(c.post(f"/v1/scenes/{sid}/cancel"), 409, "not_cancelable")
        error(c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet"}}), 409, "scene_canceled")
        assert (stack.storage / "scenes" / sid).is_dir()
        assert c.delete(f"/v1/scenes/{sid}").status_code == 204
        error(c.get(f"/v1/scenes/{sid}"), 404, "not_found")
        error(c.get(f"/v1/renders/{rid}"), 404, "not_found")
        assert not (stack.storage / "scenes" / sid).exists()


def test_a_zip_is_checked_at_upload(stack, keys, tmp_path):
    """A zip is checked when it arrives: a broken or empty zip, a zip bomb (1 MB expanding to 1 GB), names that
    leave the archive, links, a zip without poses or whose poses list too few frames, and one whose directory
    understates an entry's size are 4xx at once with their reasons, not a failed prepare later (an empty zip used
    to fail in the worker with a storage path in its message)."""
    def make(name: str, entries: dict[str, bytes], link: str | None = None) -> bytes:
        path = tmp_path / name
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
            for n, data in entries.items():
                z.writestr(n, data)
            if link:
                info = zipfile.ZipInfo(link)
                info.external_attr = (0o120777 << 16)
                z.writestr(info, "../../etc/passwd")
        return path.read_bytes()

    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        z.writestr("transforms.json", "{}")
        with z.open("frames/00000.png", "w") as f:
            for _ in range(1024):
                f.write(bytes(1024**2))
    assert bomb.stat().st_size < 2 * 1024**2
    poses = {"transforms.json": json.dumps({"frames": EIGHT_FRAMES}).encode(), "frames/00000.png": b"png"}
    understated = tmp_path / "understated.zip"  # the central directory says 3 bytes of a 4096-byte entry
    with zipfile.ZipFile(understated, "w", zipfile.ZIP_STORED) as z:
        for n, data in (poses | {"frames/00001.png": bytes(4096)}).items():
            z.writestr(n, data)
    raw = bytearray(understated.read_bytes())
    at = raw.rindex(b"PK\x01\x02", 0, raw.rindex(b"frames/00001.png") + 1)  # that entry's directory record
    raw[at + 24:at + 28] = (3).to_bytes(4, "little")  # its uncompressed size
    cases = [
        (b"PK\x03\x04" + bytes(range(256)) * 8, 400, "invalid_archive", "not a readable zip"),
        (make("empty.zip", {}), 400, "invalid_archive", "empty"),
        (bomb.read_bytes(), 413, "archive_too_large", "expands"),
        (make("escape.zip", poses | {"../../outside.txt": b"x"}), 400, "invalid_archive", "outside"),
        (make("absolute.zip", poses | {"/etc/cron.d/x": b"x"}), 400, "invalid_archive", "outside"),
        (make("link.zip", poses, link="frames/link.png"), 400, "invalid_archive", "symbolic link"),
        (make("noposes.zip", {"frames/00000.png": b"png"}), 400, "no_poses", "transforms.json"),
        (make("noframes.zip", poses | {"transforms.json": b'{"frames": []}'}), 400, "too_few_frames", "lists 0 frames"),
        (make("nolist.zip", poses | {"transforms.json": b'{"fl_x": 100}'}), 400, "invalid_archive", "lists no frames"),
        (bytes(raw), 400, "invalid_archive", "does not match"),
    ]
    with stack.client(keys["a"]) as c:
        before = c.get("/v1/scenes").json()["items"]
        for body, status, code, says in cases:
            err = error(c.post("/v1/scenes", content=body, headers={"Content-Type": "application/zip"}), status, code)
            assert says in err["message"] and str(stack.storage) not in err["message"], err
        assert c.get("/v1/scenes").json()["items"] == before
        assert c.post("/v1/scenes", content=make("good.zip", poses),
                      headers={"Content-Type": "application/zip"}).status_code == 202
    assert not list((stack.storage / "tmp").glob("*.upload"))


def test_an_upload_the_disk_cannot_hold_is_a_507(tmp_path, small_clip, small_disk):
    s = Stack(tmp_path, BULLETTIME_STORAGE=str(small_disk))  # the storage root on a 4 MiB filesystem
    try:
        key, _ = s.create_key("full")
        with s.client(key) as c:
            body = error(c.post("/v1/scenes", content=small_clip.read_bytes()), 507, "insufficient_storage")
            assert "disk" in body["message"] and c.get("/v1/scenes").json()["items"] == []
        assert not list((small_disk / "tmp").glob("*.upload"))
    finally:
        s.close()


def test_a_start_past_the_clips_end_is_refused_at_upload(stack, keys, small_clip):
    with stack.client(keys["a"]) as c:
        r = upload(c, small_clip, start=1000)
        err = error(r, 422, "invalid_request")
        assert err["field"] == "start" and "past the end of the clip" in err["message"] and " s long" in err["message"]
        assert upload(c, small_clip, start=0.5).status_code == 202  # inside it
    assert not list((stack.storage / "tmp").glob("*.upload"))


def test_frames_and_poses_zip_is_accepted(stack, small_clip, tmp_path):
    key, _ = stack.create_key("zipper")
    z = tmp_path / "capture.zip"
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("capture/transforms.json", json.dumps({"frames": EIGHT_FRAMES}))
    with stack.client(key) as c:
        r = c.post("/v1/scenes", content=z.read_bytes(), headers={"Content-Type": "application/zip"})
        assert r.status_code == 202, r.text
        assert r.json()["input"]["kind"] == "capture"
        assert (stack.storage / "scenes" / r.json()["id"] / "upload" / "capture.zip").read_bytes() == z.read_bytes()


def test_limits(tmp_path, small_clip):
    s = Stack(tmp_path, BULLETTIME_MAX_ACTIVE_JOBS="2", BULLETTIME_RATE_LIMIT_PER_MINUTE="12")
    try:
        key, _ = s.create_key("limited")
        with s.client(key) as c:
            for _ in range(2):
                assert c.post("/v1/scenes", content=small_clip.read_bytes()).status_code == 202
            r = c.post("/v1/scenes", content=small_clip.read_bytes())
            error(r, 429, "too_many_active_jobs")
            assert int(r.headers["retry-after"]) > 0
            codes = [c.get("/v1/scenes").status_code for _ in range(12)]
            assert codes[-1] == 429 and 200 in codes
            r = c.get("/v1/scenes")
            error(r, 429, "rate_limited")
            assert 0 < int(r.headers["retry-after"]) <= 61
        other, _ = s.create_key("neighbour")
        with s.client(other) as c:  # limits are per key
            assert c.get("/v1/scenes").status_code == 200
    finally:
        s.close()


def test_the_storage_quota_refuses_uploads_until_scenes_are_deleted(tmp_path, small_clip):
    clip = small_clip.read_bytes()
    quota = 2 * len(clip) + len(clip) // 2  # room for two uploads, not three (no worker: nothing else is stored)
    s = Stack(tmp_path, BULLETTIME_STORAGE_QUOTA_BYTES=str(quota), BULLETTIME_MAX_ACTIVE_JOBS="10")
    try:
        key, _ = s.create_key("thrifty")
        with s.client(key) as c:
            first, second = (c.post("/v1/scenes", content=clip).json()["id"] for _ in range(2))
            assert c.get("/v1/usage").json() == {"stored_bytes": 2 * len(clip), "quota_bytes": quota,
                                                 "active_jobs": 2, "requests_under_way": 0,
                                                 "max_active_jobs": 10}
            r = c.post("/v1/scenes", content=clip)  # announced by its Content-Length: refused before the body
            error(r, 413, "storage_quota_exceeded")
            assert f"keep {2 * len(clip)} bytes" in r.json()["error"]["message"]
            assert "DELETE /v1/scenes/{id}" in r.json()["error"]["message"]

            def chunked():  # no Content-Length: counted once the body is in, and refused then
                yield clip[:1000]
                yield clip[1000:]
            error(c.post("/v1/scenes", content=chunked()), 413, "storage_quota_exceeded")
            assert c.get("/v1/usage").json()["stored_bytes"] == 2 * len(clip)  # the refused ones left nothing
            assert sorted(p.name for p in (s.storage / "scenes").iterdir()) == sorted([first, second])

            assert c.post(f"/v1/scenes/{first}/cancel").status_code == 200  # a canceled scene keeps its upload
            error(c.post("/v1/scenes", content=clip), 413, "storage_quota_exceeded")
            assert c.delete(f"/v1/scenes/{first}").status_code == 204
            assert c.get("/v1/usage").json()["stored_bytes"] == len(clip)
            assert c.post("/v1/scenes", content=clip).status_code == 202
        other, _ = s.create_key("neighbour", tenant="elsewhere")
        with s.client(other) as c:  # the quota is the tenant's
            assert c.get("/v1/usage").json()["stored_bytes"] == 0
            assert c.post("/v1/scenes", content=clip).status_code == 202
    finally:
        s.close()


def test_the_active_job_limit_holds_under_parallel_uploads(tmp_path, small_clip):
    """10 parallel uploads from a tenant with a limit of 4: exactly 4 accepted (a check before the body and a
    create after it let all 10 in). A request that fails after taking its slot gives the slot back."""
    s = Stack(tmp_path, BULLETTIME_MAX_ACTIVE_JOBS="4", BULLETTIME_RATE_LIMIT_PER_MINUTE="10000")
    try:
        key, _ = s.create_key("racer")
        body = small_clip.read_bytes()

        def post(_):
            with s.client(key) as c:
                return c.post("/v1/scenes", content=body)
        with ThreadPoolExecutor(10) as pool:
            answers = list(pool.map(post, range(10)))
        codes = sorted(r.status_code for r in answers)
        assert codes == [202] * 4 + [429] * 6, codes
        refused = next(r for r in answers if r.status_code == 429)
        assert "has 4 " in refused.json()["error"]["message"] and "limit is 4" in refused.json()["error"]["message"]
        with s.client(key) as c:
            first = next(r for r in answers if r.status_code == 202).json()["id"]
            assert c.post(f"/v1/scenes/{first}/cancel").status_code == 200
            error(c.post("/v1/scenes", content=b"not a video at all" * 10), 415, "not_a_video")
            error(c.post("/v1/scenes", content=body[: len(body) // 2]), 400, "unreadable_video")
            assert c.post("/v1/scenes", content=body).status_code == 202  # the failures gave their slots back
            error(c.post("/v1/scenes", content=body), 429, "too_many_active_jobs")
    finally:
        s.close()


def test_the_spec_documents_every_error_status(stack):
    """Each route lists the statuses it can answer with the one error shape: a key (401, 429, 503), a path id
    (404), a body (408, 413, 415, 422), an Idempotency-Key (400, 409, 410), its own (409, 507)."""
    spec = httpx.get(stack.url + "/openapi.json").json()
    ref = {"$ref": "#/components/schemas/ErrorResponse"}
    ops = {(m.upper(), path): op for path, item in spec["paths"].items() for m, op in item.items()}
    for (method, path), op in ops.items():
        codes = set(op["responses"])
        if path.startswith("/v1/") and (method, path) != ("DELETE", "/v1/session"):
            assert {"401", "429", "503"} <= codes, (method, path)
        if "{" in path:
            assert "404" in codes, (method, path)
        for code, resp in op["responses"].items():
            if code.startswith(("4", "5")) and path.startswith("/v1/"):
                assert resp["content"]["application/json"]["schema"] == ref, (method, path, code)
    for op in (ops["POST", "/v1/scenes"], ops["POST", "/v1/scenes/{scene_id}/renders"]):
        assert {"400", "408", "409", "410", "413", "415", "422", "429"} <= set(op["responses"])
    assert "507" in ops["POST", "/v1/scenes"]["responses"]
    assert "409" in ops["GET", "/v1/renders/{render_id}/video.mp4"]["responses"]
    assert "503" in ops["GET", "/readyz"]["responses"]


def test_the_service_never_imports_torch():
    code = ("import sys; from service.app import create_app; from service.settings import ApiSettings; "
            "import service.renders, service.scenes, worker.queue, worker.jobs, bullettime.serve; "
            "create_app(ApiSettings.from_env('redis://localhost:1')).openapi(); "
            "from service.renders import _validated_path; import nsff_core.camera_paths, nsff_core.config; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_what_a_careless_client_sends_gets_the_documented_answer(stack, keys, scene):
    """Issue 36's smaller findings, each the way the API documents it."""
    with stack.client(keys["a"]) as c:
        long_id = "scn_" + "x" * 50_000  # httpx sends up to 64 KiB of URL
        body = error(c.get(f"/v1/scenes/{long_id}"), 404, "not_found")
        assert len(body["message"]) < 300 and "50004 characters" in body["message"]  # not echoed whole
        # a trailing slash: a 404 saying so, never a 307 to whatever Host header the client sent
        r = c.get(f"/v1/scenes/{scene['id']}/", headers={"Host": "evil.example"}, follow_redirects=False)
        assert "trailing slash" in error(r, 404, "not_found")["message"] and "location" not in r.headers
        # JSON nested past the parser's limit: the documented 422, not a 400
        deep = b"[" * 100_000 + b"]" * 100_000
        r = c.post(f"/v1/scenes/{scene['id']}/renders", content=deep, headers={"Content-Type": "application/json"})
        error(r, 422, "invalid_request")
        # a camera path's frame rate is bounded as a preset's is
        path = {"camera_type": "perspective", "render_width": 32, "render_height": 18, "fps": 1e308,
                "camera_path": [{"camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "fov": 50}]}
        r = c.post(f"/v1/scenes/{scene['id']}/renders", json={"camera_path": path})
        assert "from 1 to 240 frames a second" in error(r, 422, "invalid_camera_path")["message"]
        r = c.post(f"/v1/scenes/{scene['id']}/renders", json={"camera_path": {**path, "fps": 1e-308}})
        assert "from 1 to 240 frames a second" in error(r, 422, "invalid_camera_path")["message"]
        r = c.post(f"/v1/scenes/{scene['id']}/renders", json={"preset": {"name": "bullet", "fps": 1e-308}})
        error(r, 422, "invalid_request")
        # a 405 names every method the path takes
        r = c.put("/v1/scenes")
        error(r, 405, "method_not_allowed")
        assert set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "POST"}
    with stack.client(None) as c:
        for url in ("/healthz", "/readyz", "/"):  # every GET answers HEAD, the unauthenticated ones too
            r = c.head(url)
            assert r.status_code == 200 and r.content == b"", (url, r.status_code)
    # a malformed Range is ignored (RFC 9110): the whole file, not a plain-text 400
    with stack.client(None) as c:
        for bad in ("bytes=abc", "bytes=5-2", "lines=0-1"):
            r = c.get("/favicon.ico", headers={"Range": bad})
            assert r.status_code == 200 and r.content == (ROOT / "service" / "web" / "favicon.svg").read_bytes(), bad
    # a key's name with a line break would forge lines of logs and listings: refused
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "evil\r\nroot"], env=stack.env,
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "control character" in r.stderr
    # a 5,000-character name would swamp every listing: refused, a 100-character one made
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "n" * 5000], env=stack.env,
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "5000 characters long; use at most 100" in r.stderr
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "keys", "create", "m" * 100], env=stack.env,
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
