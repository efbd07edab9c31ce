"""bench/gpu.sh, the GPU figures' one command (issue 23), in its CPU smoke mode: the script cannot rot unseen."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_bench_smoke_run_writes_its_figures(tmp_path):
    # the GPU machine has neither COLMAP nor ffmpeg (KINDS.md's package list): the run must not import them
    absent = tmp_path / "absent"
    absent.mkdir()
    for name in ("pycolmap", "imageio_ffmpeg"):
        (absent / f"{name}.py").write_text(f"raise ImportError('{name} is not installed on the GPU machine')\n")
    env = {**os.environ, "PYTHON": sys.executable, "OUT": str(tmp_path / "out"), "PYTHONPATH": str(absent),
           "BULLETTIME_BENCH_OUT": str(tmp_path / "bench")}
    done = subprocess.run([str(ROOT / "bench" / "gpu.sh"), "--smoke"], env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    figures = json.loads((tmp_path / "out" / "gpu.json").read_text())
    assert figures["smoke"] and figures["scene"] == "64x36x8"
    assert [r["label"] for r in figures["runs"]] == ["rfct-fast", "rfct-paper"]
    for r in figures["runs"]:
        assert r["steps"] > 0 and r["steps_per_s"] > 0 and r["error"] is None
        assert r["curve"] and all(10 < c["psnr"] < 60 and 5 < c["psnr_moving"] < 60 for c in r["curve"])
        assert r["render_512x288_s"] > 0 and r["render_512x288_s_4_samples"] > 0
    # the GPU run renders the sharp frames only, and writes no mp4: the GPU machine has no ffmpeg
    cap = tmp_path / "bench" / "synthetic_64x36_8_frames_only"
    assert (cap / "train" / "transforms.json").exists() and not (cap / "train_blur").exists()
    assert not list(cap.glob("*.mp4"))
    log = (tmp_path / "out" / "gpu.log").read_text()
    assert "| rfct-fast | 0.1 |" in log and "| rfct-paper | 0.1 |" in log  # the table the run prints
