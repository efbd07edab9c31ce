"""Shots at the clip's own size: prepare keeps the frames at it (undistorted as the working ones are), a run's
sources link them, and a render asked for `--size source` comes out at that size, textured from them."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np

from nsff_core.files import read_json
from nsff_core.images import read_rgb
from nsff_core.metrics import psnr
from nsff_core.pose_eval import pose_errors
from nsff_core.prepare.options import FrameSelection
from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.prepare.quality import scene_poses
from nsff_core.shots import output_size, size_asked


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "bullettime.cli", *args]


def test_output_sizes():
    assert output_size("", (10, 20), (30, 40), (50, 60)) == (10, 20)
    assert output_size("working", (10, 20), (30, 40), (50, 60)) == (30, 40)
    assert output_size("source", (10, 20), (30, 40), (50, 60)) == (50, 60)
    assert output_size("source", (10, 20), (30, 40), None) == (30, 40)  # the clip was no larger than that
    assert output_size("640x360", (10, 20), (30, 40), None) == (640, 360)
    # the clip's own size at most 1080 px on its long side, the aspect kept, even: 1920 x 0.5625 = 1080,
    # 1080 x 0.5625 = 607.5 -> 608
    assert output_size("source", (10, 20), (30, 40), (1920, 1080)) == (1080, 608)
    assert output_size("source", (10, 20), (30, 40), (1080, 1920)) == (608, 1080)
    assert output_size("source", (10, 20), (30, 40), (1080, 720)) == (1080, 720)
    # the size a render goes by: its own, else a posted path's or a sized preset's, else the footage's
    assert size_asked("working", True, True) == "working"
    assert size_asked(None, True, False) == size_asked(None, False, True) == ""
    assert size_asked(None, False, False) == "source"
    for bad in ("641x360", "big", "8x8"):
        try:
            output_size(bad, (10, 20), (30, 40), None)
        except ValueError as e:
            assert "even" in str(e) or "WIDTHxHEIGHT" in str(e)
        else:
            raise AssertionError(bad)


def test_a_shot_at_the_clips_own_size(small_clip, tmp_path):
    scene = tmp_path / "scene"
    report = prepare(small_clip, scene, PrepareOptions(selection=FrameSelection(height=48)))
    tf = read_json(scene / "transforms.json")
    assert tf["full_size"] == [160, 90] and (tf["w"], tf["h"]) == (86, 48)
    assert report["source"]["full_size_kept"] is True
    # COLMAP read the frames at the clip's size (SIFT at 86x48 mapped 2-3 of the 16), its camera brought down
    assert report["poses"]["sfm_size"] == [160, 90] and report["poses"]["registered_fraction"] >= 0.9
    truth = read_json(small_clip.parent / "train" / "transforms.json")
    assert abs(tf["fl_x"] / (truth["fl_x"] * 86 / 160) - 1) < 0.05, (tf["fl_x"], truth["fl_x"])  # 2-3% in 8 runs
    est, posed = scene_poses(scene)
    err = pose_errors(est, np.array([truth["frames"][f["frame_index"]]["transform_matrix"] for f in posed]))
    assert err["rotation_deg_mean"] < 0.5, err
    for f in tf["frames"]:
        full, working = read_rgb(scene / f["full_file_path"]), read_rgb(scene / f["file_path"])
        assert full.shape == (90, 160, 3)
        # the same undistorted frame: the full one brought down to the working size is the working one
        small = cv2.resize(full, (86, 48), interpolation=cv2.INTER_AREA)
        assert psnr(small.astype(np.float32) / 255, working.astype(np.float32) / 255) > 30

    run = tmp_path / "run"
    r = subprocess.run(_cli("train", str(scene), "--out", str(run), "--preset", "nsff-cpu", "--steps", "30"),
                       capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr.decode()
    sources = read_json(run / "sources" / "sources.json")
    # one full-size frame per posed frame (COLMAP leaves out a few of the 16 on some CPUs)
    assert sources["full_size"] == [160, 90]
    assert len(list((run / "sources" / "images_full").glob("*.png"))) == len(tf["frames"])
    out = tmp_path / "shot"
    # a preset's shot is at the clip's own size by default
    r = subprocess.run(_cli("render", str(run), "--preset", "bullet", "--frames", "3", "--out", str(out)),
                       capture_output=True, timeout=600)
    assert r.returncode == 0, r.stderr.decode()
    assert b"160x90, textured from the clip's frames" in r.stdout
    assert json.loads((out / "camera_path.json").read_text())["render_width"] == 160
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (160, 90)
    # the fields' own colours, on request, at the working size
    r = subprocess.run(_cli("render", str(run), "--preset", "bullet", "--frames", "2", "--field-only", "--size",
                            "working", "--out", str(tmp_path / "plain")), capture_output=True, timeout=600)
    assert r.returncode == 0 and b"86x48, the fields' colours only" in r.stdout, r.stderr.decode()
