"""The product end to end on a real stack: upload a clip over HTTP, a real worker prepares and trains it,
renders come back as H.264 mp4 (with Range), PNG frames and a zip; signed webhooks; a failed scene; cancel
during training stops the job within seconds and frees the worker."""
from __future__ import annotations

import io
import json
import struct
import time
import zipfile

import cv2
import numpy as np
import pytest
from rq import Worker
from rq.job import Job, JobStatus

from tests.stack import Receiver, Stack, moment_times, probe_video, upload, wait_for, write_static_clip
from worker import webhooks

pytestmark = [pytest.mark.service, pytest.mark.long]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("jobs"), BULLETTIME_ALLOW_PRIVATE_WEBHOOKS="1")  # the receiver is local
    s.start_worker()
    yield s
    s.close()


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def check_moment(c, scene: dict, cams: dict) -> None:
    """The frozen moment: the static layer and the moving one at the source frame nearest the time asked, in the
    cameras' frame (most points seen by the cameras), its header's count; a time outside [0, 1] is a 422."""
    from nsff_core.cameras import Intrinsics, project
    from nsff_core.moment import DYNAMIC, STATIC, decode_blocks

    r = c.get(scene["links"]["moment"], params={"time": 0.3})
    assert r.status_code == 200 and r.headers["content-type"] == "application/vnd.bullettime.moment", r.text
    blocks = decode_blocks(r.content)
    assert [b["layer"] for b in blocks] == [STATIC, DYNAMIC]
    assert sum(len(b["points"]) for b in blocks) == int(r.headers["x-moment-points"]) > 1000
    times = [f["time"] for f in cams["frames"]]
    nearest = min(moment_times(times), key=lambda t: abs(t - 0.3))
    assert abs(float(r.headers["x-moment-time"]) - nearest) < 1e-5 and abs(blocks[1]["time"] - nearest) < 1e-5
    # a moment between frames: the nearer frame's moving points, moved by the scene flow (not that frame's own)
    between = [t for t in moment_times(times) if t not in times][0]
    carried = decode_blocks(c.get(scene["links"]["moment"], params={"time": between}).content)[1]
    src = min(times, key=lambda t: abs(t - between))
    own = decode_blocks(c.get(scene["links"]["moment"], params={"time": src}).content)[1]
    assert len(carried["points"]) == len(own["points"]) > 0 and (carried["colours"] == own["colours"]).all()
    assert 0 < np.abs(carried["points"] - own["points"]).max()
    frame = cams["frames"][times.index(min(times, key=lambda t: abs(t - 0.3)))]
    intr = Intrinsics.of_frame(cams, frame)
    uv, z = project(blocks[0]["points"].astype(np.float64), np.array(frame["transform_matrix"]), intr.matrix())
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    assert inside.mean() > 0.5, inside.mean()
    assert c.get(scene["links"]["moment"], params={"time": 1.5}).status_code == 422
    head = c.head(scene["links"]["moment"], params={"time": 0.3})
    assert head.status_code == 200 and int(head.headers["content-length"]) == len(r.content)


def check_live(c, scene: dict, cams: dict) -> None:
    """The live view's data: its index names every frame with the cameras' own poses and times and states each
    block's size, which live.bin sends back to back (the whole size in its Content-Length, also for a HEAD)."""
    from nsff_core.live_scene import decode_frame

    index = c.get(scene["links"]["live"])
    assert index.status_code == 200, index.text
    index = index.json()
    assert [f["time"] for f in index["frames"]] == pytest.approx([f["time"] for f in cams["frames"]])
    for f, cam in zip(index["frames"], cams["frames"]):
        assert np.allclose(np.reshape(f["c2w"], (4, 4)), cam["transform_matrix"], atol=1e-5)
    r = c.get(index["links"]["frames"])
    assert r.status_code == 200 and r.headers["content-type"] == "application/vnd.bullettime.live"
    assert len(r.content) == index["bytes"] == sum(f["bytes"] for f in index["frames"]) == int(r.headers["content-length"])
    at = 0
    for f in index["frames"]:
        block = decode_frame(r.content[at:at + f["bytes"]])
        assert (block["width"], block["height"]) == tuple(index["size"]) and block["static"].any()
        at += f["bytes"]
    head = c.head(index["links"]["frames"])
    assert head.status_code == 200 and int(head.headers["content-length"]) == index["bytes"]


def test_upload_train_render_download(stack, small_clip, tmp_path):
    key, hook_secret = stack.create_key("studio")
    hooks = Receiver(fail_first=True)
    with stack.client(key) as c:
        # the studio's box around its subject: on the frame nearest 0.6 s, the left half of the frame
        r = upload(c, small_clip, name="e2e", train_steps=60, webhook_url=hooks.url, subject_box="0.6,0,0,0.5,1",
                   config=["train.preview_every=20", "train.checkpoint_every=20", "train.holdout_min_frames=10"])
        assert r.status_code == 202, r.text
        sid = r.json()["id"]
        seen = set()
        deadline = time.monotonic() + 240
        while (scene := c.get(f"/v1/scenes/{sid}").json())["state"] not in ("ready", "failed"):
            if (scene["state"], scene["stage"]) not in seen:  # no frozen moment before training has ended
                r = c.get(f"/v1/scenes/{sid}/moment")
                assert r.status_code == 404 and r.json()["error"]["code"] == "no_moment", r.text
                r = c.get(f"/v1/scenes/{sid}/live.bin")
                assert r.status_code == 404 and r.json()["error"]["code"] == "no_live", r.text
            seen.add((scene["state"], scene["stage"]))
            assert time.monotonic() < deadline, scene
            time.sleep(0.2)
        assert scene["state"] == "ready", scene["error"]
        assert ("training", "train") in seen
        assert scene["prepare"]["registered"] == scene["prepare"]["frames"] == 16
        assert scene["train"]["steps"] == 60 and scene["progress"]["fraction"] == 1.0
        # frame 5 of 16 held out of training (every 10th inner frame), scored once trained
        q = scene["quality"]
        assert q["frames"] == [5] and q["step"] == 60 and 5 < q["psnr"] < 60 and 0 < q["ssim"] <= 1, q
        # of the textured render, as renders are; the fields' own colours beside it
        assert q["textured"] is True and 5 < q["field_only"]["psnr"] < 60 and q["field_only"]["psnr"] != q["psnr"]
        assert scene["prepare"]["working_size"] == scene["prepare"]["source_size"] == [160, 90]
        # taken from the box (12 frames a second: frame 7 is filmed at 0.58 s), shown as six frames in a sheet
        assert scene["prepare"]["subject"]["seed"] == "box" and scene["prepare"]["subject"]["seed_frame"] == 7
        sheet = c.get(scene["links"]["subject"])
        assert sheet.status_code == 200 and sheet.headers["content-type"] == "image/jpeg"
        assert cv2.imdecode(np.frombuffer(sheet.content, np.uint8), cv2.IMREAD_COLOR).shape == (180, 480, 3)
        assert png_size(c.get(scene["links"]["preview"]).content)[0] > 0
        cams = c.get(f"/v1/scenes/{sid}/cameras").json()
        assert len(cams["frames"]) == 16 and "transform_matrix" in cams["frames"][0]
        check_moment(c, scene, cams)
        check_live(c, scene, cams)
        with stack.client(stack.create_key("moment-neighbour")[0]) as other:
            for link in (scene["links"]["moment"], scene["links"]["live"], f"/v1/scenes/{sid}/live.bin"):
                assert other.get(link).status_code == 404, link

        # a path designed from the preset, posted back; and a preset by name: many renders per scene
        path = c.get(f"/v1/scenes/{sid}/paths/bullet", params={"frames": 8, "width": 96, "height": 54}).json()
        assert len(path["camera_path"]) == 8 and path["render_width"] == 96
        r1 = c.post(f"/v1/scenes/{sid}/renders", json={"camera_path": path}, headers={"Idempotency-Key": "r1"})
        r2 = c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "slowmo", "frames": 5, "width": 64,
                                                                   "height": 36}, "samples": 6, "textured": False})
        assert r1.status_code == r2.status_code == 202
        rid = r1.json()["id"]
        render = wait_for(c, f"/v1/renders/{rid}", {"ready", "failed"}, 180, stack)
        assert render["state"] == "ready", render["error"]
        assert render["result"]["frames"] == 8
        other = wait_for(c, f"/v1/renders/{r2.json()['id']}", {"ready", "failed"}, 180, stack)
        assert other["state"] == "ready" and other["result"]["frames"] == 5
        assert other["samples"] == 6 and render["samples"] is None  # a quick preview; the run's own count
        # textured from the clip's frames by default (the train stage left the run its sources); on request not
        assert render["textured"] is True and render["result"]["textured"] is True
        assert other["textured"] is False and other["result"]["textured"] is False
        assert [x["id"] for x in c.get(f"/v1/scenes/{sid}/renders").json()["items"]] == [r2.json()["id"], rid]
        # a preset without a size of its own: the clip's own size, as the scene says it before rendering
        assert scene["prepare"]["render_sizes"] == {"working": [160, 90], "source": [160, 90]}
        assert scene["train"]["render_s_per_megapixel"] > 0
        r3 = c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet", "frames": 2}})
        plain = wait_for(c, f"/v1/renders/{r3.json()['id']}", {"ready", "failed"}, 180, stack)
        assert plain["state"] == "ready" and [plain["result"][k] for k in ("width", "height")] == [160, 90]

        video = c.get(render["links"]["video"])
        assert video.headers["content-type"] == "video/mp4"
        (tmp_path / "shot.mp4").write_bytes(video.content)
        info = probe_video(tmp_path / "shot.mp4")
        assert info == {"codec": "h264", "width": 96, "height": 54, "frames": 8, "pix_fmt": "yuv420p"}
        assert video.content.find(b"moov") < video.content.find(b"mdat")  # +faststart: plays while loading
        part = c.get(render["links"]["video"], headers={"Range": "bytes=100-299"})
        assert part.status_code == 206 and part.content == video.content[100:300]
        assert part.headers["content-range"] == f"bytes 100-299/{len(video.content)}"
        head = c.head(render["links"]["video"])  # what a player or `curl -I` asks first
        assert head.status_code == 200 and head.content == b""
        assert int(head.headers["content-length"]) == len(video.content)

        z = zipfile.ZipFile(io.BytesIO(c.get(render["links"]["frames_zip"]).content))
        assert sorted(z.namelist()) == [f"frames/{i:05d}.png" for i in range(8)]
        assert png_size(z.read("frames/00003.png")) == (96, 54)
        frame = c.get(f"/v1/renders/{rid}/frames/3.png")
        assert frame.headers["content-type"] == "image/png" and frame.content == z.read("frames/00003.png")
        assert c.get(f"/v1/renders/{rid}/frames/8.png").status_code == 404

        again = c.post(f"/v1/scenes/{sid}/renders", json={"camera_path": path}, headers={"Idempotency-Key": "r1"})
        assert again.status_code == 200 and again.json()["id"] == rid

        # the quota counts what the stages stored: the upload, the prepared scene, the run, the shots
        on_disk = sum(p.stat().st_size for d in (stack.storage / "scenes" / sid, stack.storage / "renders" / rid,
                                                 stack.storage / "renders" / r2.json()["id"],
                                                 stack.storage / "renders" / r3.json()["id"])
                      for p in d.rglob("*") if p.is_file())
        assert c.get("/v1/usage").json()["stored_bytes"] == on_disk > 2 * small_clip.stat().st_size

    # every state change was posted, signed with the tenant's secret; the refused first one was retried
    deadline = time.monotonic() + 30
    while "scene.ready" not in hooks.events() and time.monotonic() < deadline:
        time.sleep(0.5)
    hooks.server.shutdown()
    events = hooks.events()
    assert events.count("scene.queued") == 2  # the first answer was 500, so it came again
    # deliveries are not ordered (a retry comes later); each says when its change happened
    by_time = sorted({json.loads(b)["event"]: json.loads(b)["at"] for _, b in hooks.calls}.items(), key=lambda x: x[1])
    assert [e for e, _ in by_time] == ["scene.queued", "scene.preparing", "scene.training", "scene.ready"]
    for headers, body in hooks.calls:
        assert webhooks.verify(hook_secret, body, headers[webhooks.HEADER])
        assert not webhooks.verify("whsec_other", body, headers[webhooks.HEADER])


def test_a_failed_scene_says_why_and_cannot_be_rendered(stack, tmp_path):
    key, _ = stack.create_key("static-filmer")
    with stack.client(key) as c:
        r = upload(c, write_static_clip(tmp_path / "static.mp4"))
        assert r.status_code == 202, r.text
        scene = wait_for(c, f"/v1/scenes/{r.json()['id']}", {"failed", "ready"}, 120, stack)
        assert scene["state"] == "failed" and scene["stage"] == "prepare"
        assert scene["error"]["code"] == "camera_static"
        assert "camera does not move" in scene["error"]["message"]
        r = c.post(f"/v1/scenes/{scene['id']}/renders", json={"preset": {"name": "bullet"}})
        assert r.status_code == 409 and r.json()["error"]["code"] == "scene_failed"
        assert "camera does not move" in r.json()["error"]["message"]


def _no_server_path(text: str, stack: Stack) -> None:
    """Nothing of the server's own in a message: its folders (the stack's root, /tmp), a raw OS error."""
    for leak in (str(stack.root), str(stack.storage), "/tmp/", "/root/", "Errno", "Traceback"):
        assert leak not in text, (leak, text)


def test_no_error_a_client_sees_names_a_server_path(stack, small_clip, tmp_path):
    """Failed prepares (a clip of 4 frames, a camera that does not move), the render queued behind one and
    refused requests (4xx bodies): each message is the project's own sentence, without a server path."""
    from nsff_core.images import write_mp4

    key, _ = stack.create_key("careless")
    fake = write_mp4(tmp_path / "holiday.mp4", [np.full((64, 64, 3), 40 * i, np.uint8) for i in range(4)], fps=10)
    seen = []
    with stack.client(key) as c:
        for clip in (fake, write_static_clip(tmp_path / "static.mp4")):
            r = upload(c, clip)
            assert r.status_code == 202, r.text
            sid = r.json()["id"]
            waiting = c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet", "frames": 4}})
            scene = wait_for(c, f"/v1/scenes/{sid}", {"failed", "ready"}, 120, stack)
            assert scene["state"] == "failed", scene
            seen.append(scene["error"]["message"])
            if waiting.status_code == 202:  # queued behind the scene: failed with it
                render = wait_for(c, f"/v1/renders/{waiting.json()['id']}", {"failed"}, 60, stack)
                assert render["error"]["code"] == "scene_failed"
                seen.append(render["error"]["message"])
            else:
                seen.append(waiting.json()["error"]["message"])
        assert "4 frames" in seen[0], seen[0]
        bad = [c.post(f"/v1/scenes/{sid}/renders", json={"camera_path": {"fps": 1e-308}}),
               c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet", "fps": 1e-308}}),
               c.get("/v1/scenes/scn_0000000000000000"), c.get("/v1/renders/rnd_0000000000000000/video.mp4"),
               c.post("/v1/scenes", content=b"", headers={"Content-Type": "video/mp4"}),
               c.post("/v1/scenes", content=b"PK\x03\x04broken", headers={"Content-Type": "application/zip"})]
    assert all(400 <= r.status_code < 500 for r in bad), [(r.status_code, r.text) for r in bad]
    seen += [r.json()["error"]["message"] for r in bad]
    print("\n".join(seen))
    for message in seen:
        _no_server_path(message, stack)


def test_cancel_during_training_stops_it_and_frees_the_worker(stack, small_clip, tmp_path):
    key, _ = stack.create_key("impatient")
    with stack.client(key) as c:
        sid = upload(c, small_clip, train_steps=100000, config=["train.log_every=1"]).json()["id"]
        deadline = time.monotonic() + 120
        while "step" not in ((scene := c.get(f"/v1/scenes/{sid}").json())["progress"] or {}).get("message", ""):
            assert time.monotonic() < deadline and scene["state"] in ("queued", "preparing", "training"), scene
            time.sleep(0.2)
        # in words: the stage, then the step of the given total (no stage code, no second ETA)
        assert scene["progress"]["message"].startswith("Training: step "), scene["progress"]
        assert " of 100000, training-batch PSNR " in scene["progress"]["message"], scene["progress"]
        job = Job.fetch(f"train-{sid}", connection=stack.conn)
        assert job.get_status() == JobStatus.STARTED
        t0 = time.monotonic()
        assert c.post(f"/v1/scenes/{sid}/cancel").json()["state"] == "canceled"
        while Worker.all(connection=stack.conn)[0].get_state() != "idle":
            assert time.monotonic() - t0 < 10, "the worker is still busy 10 s after the cancel"
            time.sleep(0.1)
        stopped_s = time.monotonic() - t0
        print(f"cancel -> worker idle in {stopped_s:.2f} s")
        assert job.get_status(refresh=True) != JobStatus.STARTED
        log = stack.storage / "scenes" / sid / "run" / "log.jsonl"
        n = len(log.read_text().splitlines())
        time.sleep(2)
        assert len(log.read_text().splitlines()) == n  # no more steps
        assert c.get(f"/v1/scenes/{sid}").json()["state"] == "canceled"  # nothing wrote over the cancel
        # the freed worker takes the next job at once
        nxt = upload(c, write_static_clip(tmp_path / "next.mp4")).json()["id"]
        assert wait_for(c, f"/v1/scenes/{nxt}", {"failed", "ready"}, 60, stack)["state"] == "failed"


def test_frames_with_known_poses_skip_sfm(stack, small_clip, tmp_path):
    """A zip of frames plus transforms.json (the synthetic capture's training views) prepares with its own poses."""
    train = small_clip.parent / "train"
    z = tmp_path / "capture.zip"
    with zipfile.ZipFile(z, "w") as f:
        for p in sorted(train.rglob("*")):
            if p.is_file() and "gt" not in p.relative_to(train).parts:
                f.write(p, f"take/{p.relative_to(train)}")
    key, _ = stack.create_key("posed")
    with stack.client(key) as c:
        r = c.post("/v1/scenes", params={"train_steps": 3}, content=z.read_bytes(),
                   headers={"Content-Type": "application/zip"})
        assert r.status_code == 202, r.text
        scene = wait_for(c, f"/v1/scenes/{r.json()['id']}", {"ready", "failed"}, 120, stack)
        assert scene["state"] == "ready", scene["error"]
        assert scene["prepare"]["pose_source"] != "colmap"
        assert scene["prepare"]["frames"] == len(json.loads((train / "transforms.json").read_text())["frames"])
