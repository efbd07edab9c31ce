"""Each bad input gets a PrepareError naming the stage, the cause and what to do; work done stays on disk."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from nsff_core.files import read_json
from nsff_core.images import write_mp4, write_rgb
from nsff_core.prepare.errors import PrepareError
from nsff_core.prepare.pipeline import PrepareOptions, prepare


def _fails(inp, out, code, **opts):
    with pytest.raises(PrepareError) as e:
        prepare(inp, out, PrepareOptions(**opts))
    assert e.value.code == code, str(e.value)
    assert e.value.hint and e.value.stage in str(e.value)
    return e.value


def test_not_a_video(tmp_path):
    fake = tmp_path / "clip.mp4"
    fake.write_text("this is a shopping list, not a video\n")
    err = _fails(fake, tmp_path / "s", "not_a_video")
    assert "clip.mp4" in str(err) and "mp4" in err.hint
    doc = tmp_path / "notes.txt"
    doc.write_text("hello")
    _fails(doc, tmp_path / "s2", "not_a_video")


def test_empty_upload(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.touch()
    _fails(empty, tmp_path / "s", "empty_file")


def test_truncated_and_corrupt_video(synthetic, tmp_path):
    data = (synthetic / "clip.mp4").read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 3])
    err = _fails(cut, tmp_path / "s", "truncated_video")
    assert "truncated" in str(err)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(data[:32] + bytes(np.random.default_rng(0).integers(0, 255, 5000, dtype=np.uint8)))
    err = _fails(junk, tmp_path / "s2", "unreadable_video")
    assert "truncated or corrupt" in str(err)


def test_too_few_frames(synthetic, tmp_path):
    frames = [np.full((64, 64, 3), 40 * i, np.uint8) for i in range(4)]
    write_mp4(tmp_path / "short.mp4", frames, fps=10)
    err = _fails(tmp_path / "short.mp4", tmp_path / "s", "too_few_frames")
    assert "only 4 frames" in str(err)


def _textured(h, w, seed):
    rng = np.random.default_rng(seed)
    import cv2

    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return img


def test_camera_that_does_not_move(tmp_path):
    bg = _textured(144, 256, 1)
    frames = []
    for i in range(12):  # a static shot of a moving square
        f = bg.copy()
        f[40:80, 20 + 8 * i: 60 + 8 * i] = (255, 40, 40)
        frames.append(f)
    write_mp4(tmp_path / "tripod.mp4", frames, fps=10)
    err = _fails(tmp_path / "tripod.mp4", tmp_path / "s", "camera_static")
    assert "does not move" in str(err)


def test_colmap_registering_too_few_frames_keeps_work(tmp_path):
    # Unrelated images: lots of flow, nothing COLMAP can match into one model.
    frames = [_textured(144, 256, s) for s in range(10)]
    write_mp4(tmp_path / "unrelated.mp4", frames, fps=10)
    with pytest.raises(PrepareError) as e:
        prepare(tmp_path / "unrelated.mp4", tmp_path / "s", PrepareOptions())
    assert e.value.code in ("sfm_failed", "sfm_too_few_registered") and e.value.stage == "poses"
    report = read_json(tmp_path / "s" / "report.json")
    assert report["status"] == "failed" and report["error"]["code"] == e.value.code
    assert len(list((tmp_path / "s" / "colmap" / "images").iterdir())) == 10  # what was computed stays
    assert "colmap" in report["kept"]


def test_transforms_json_that_does_not_match_its_images(synthetic, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(synthetic / "train", cap)
    tf = read_json(cap / "transforms.json")
    (cap / tf["frames"][3]["file_path"]).unlink()
    err = _fails(cap, tmp_path / "s", "transforms_mismatch")
    assert tf["frames"][3]["file_path"] in str(err)
    write_rgb(cap / tf["frames"][3]["file_path"], np.zeros((10, 10, 3), np.uint8))  # one image of another size
    _fails(cap, tmp_path / "s2", "mixed_sizes")
    shutil.copy(synthetic / "train" / tf["frames"][3]["file_path"], cap / tf["frames"][3]["file_path"])
    (cap / "transforms.json").write_text(json.dumps({**tf, "w": 300}))  # stated size differs from the images
    err = _fails(cap, tmp_path / "s4", "transforms_mismatch")
    assert "300x144" in str(err)
    (cap / "transforms.json").write_text("{ not json")
    _fails(cap, tmp_path / "s3", "transforms_mismatch")


def test_llff_with_wrong_pose_count(tmp_path):
    from tests.conftest import shared_data

    fern = shared_data("fern_llff")
    cap = tmp_path / "llff"
    shutil.copytree(fern / "images_8", cap / "images_8")
    np.save(cap / "poses_bounds.npy", np.load(fern / "poses_bounds.npy")[:15])
    err = _fails(cap, tmp_path / "s", "transforms_mismatch")
    assert "15 poses" in str(err)


def test_output_is_never_silently_overwritten(synthetic, tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    _fails(synthetic / "clip.mp4", out, "output_exists")
    assert (out / "precious.txt").read_text() == "keep me"


def test_missing_weights_are_named(synthetic, tmp_path):
    err = _fails(synthetic / "train", tmp_path / "s", "weights_missing", flow_weights=str(tmp_path / "raft.pt"))
    assert "raft.pt" in str(err)


def test_cli_prints_the_error_and_exits_nonzero(tmp_path):
    fake = tmp_path / "clip.mov"
    fake.write_text("nope")
    r = subprocess.run([sys.executable, "-m", "bullettime.cli", "prepare", str(fake), "--out", str(tmp_path / "s")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert "error: prepare failed at frames" in r.stderr and "clip.mov" in r.stderr


def test_a_zip_that_does_not_fit_the_disk_is_refused_before_unpacking(tmp_path, small_disk):
    import zipfile

    from worker.jobs import _extract_capture

    archive = tmp_path / "capture.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as z:  # 16 MiB of frames for a 4 MiB disk
        z.writestr("transforms.json", json.dumps({"frames": [{"file_path": f"frames/{k:05d}.png"} for k in range(8)]}))
        z.writestr("frames/00000.png", np.random.default_rng(0).bytes(16 * 1024**2))
    with pytest.raises(PrepareError) as e:
        _extract_capture(archive, small_disk / "capture")
    assert e.value.code == "disk_full" and "GiB free" in e.value.cause
    assert list(small_disk.iterdir()) == []  # nothing half-unpacked


def test_a_clip_whose_scene_does_not_fit_the_disk_is_refused_before_anything_is_written(small_clip, small_disk):
    err = _fails(small_clip, small_disk / "scene", "disk_full")  # 16 frames at 160x90: up to 7 MiB
    assert "MiB free" in err.cause and "--max-frames" in err.hint
    assert not (small_disk / "scene" / "images").exists()
