"""The `bullettime` command end to end, as a user runs it (a real subprocess)."""
import subprocess
import sys

from nsff_core.files import read_json


def _run(*args):
    return subprocess.run([sys.executable, "-m", "bullettime.cli", *args], capture_output=True, text=True)


def test_synthetic_then_prepare_from_the_command_line(tmp_path):
    r = _run("synthetic", str(tmp_path / "cap"), "--width", "96", "--height", "54", "--frames", "10")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "cap" / "clip.mp4").stat().st_size > 0
    r = _run("prepare", str(tmp_path / "cap" / "train"), "--out", str(tmp_path / "scene"))
    assert r.returncode == 0, r.stderr
    assert "frames registered: 10/10" in r.stdout and "poses from transforms.json" in r.stdout
    assert "done: scene ready" in r.stderr  # one progress line per stage in a log
    assert len(read_json(tmp_path / "scene" / "transforms.json")["frames"]) == 10
    # a second run into the same folder is refused, and nothing is replaced
    before = (tmp_path / "scene" / "transforms.json").read_bytes()
    r = _run("prepare", str(tmp_path / "cap" / "train"), "--out", str(tmp_path / "scene"))
    assert r.returncode == 1 and "--force" in r.stderr
    assert (tmp_path / "scene" / "transforms.json").read_bytes() == before
