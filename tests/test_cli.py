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
    # the studio's box around the subject; a malformed one says what it should be, before any work
    r = _run("prepare", str(tmp_path / "cap" / "train"), "--out", str(tmp_path / "boxed"),
             "--subject-box", "0.1,0.2,0.1,0.8,0.9")  # frames at 30 a second (assumed)
    assert r.returncode == 0, r.stderr
    assert "the subject: found from your box (frame 3)" in r.stdout, r.stdout
    assert (tmp_path / "boxed" / "subject" / "sheet.jpg").stat().st_size > 0
    r = _run("prepare", str(tmp_path / "cap" / "train"), "--out", str(tmp_path / "bad"), "--subject-box", "0.3,0.9")
    assert r.returncode == 1 and "not five numbers" in r.stderr and "TIME,X0,Y0,X1,Y1" in r.stderr
    assert not (tmp_path / "bad" / "report.json").exists()


def test_path_presets_and_train_errors_from_the_command_line(tmp_path):
    r = _run("synthetic", str(tmp_path / "cap"), "--width", "64", "--height", "36", "--frames", "8")
    assert r.returncode == 0, r.stderr
    scene = tmp_path / "cap" / "train"
    r = _run("path", str(scene), "--preset", "bullet", "--frames", "12", "--time", "0.25", "--out",
             str(tmp_path / "bullet.json"))
    assert r.returncode == 0, r.stderr
    path = read_json(tmp_path / "bullet.json")
    assert len(path["camera_path"]) == 12 and {c["render_time"] for c in path["camera_path"]} == {0.25}
    assert (path["render_width"], path["render_height"]) == (64, 36)
    r = _run("path", str(scene), "--preset", "replay", "--out", str(tmp_path / "replay.json"))
    assert r.returncode == 0 and len(read_json(tmp_path / "replay.json")["camera_path"]) == 8
    # training errors say what was wrong
    r = _run("train", str(tmp_path / "nowhere"), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "bullettime prepare" in r.stderr
    r = _run("train", str(scene), "--out", str(tmp_path / "run"), "--set", "loss.b9=1")
    assert r.returncode == 2 and "unknown config key 'loss.b9'" in r.stderr
    r = _run("train", str(scene), "--out", str(tmp_path / "run"), "--resume", "--preset", "nsff-cpu")
    assert r.returncode == 2 and "keeps its saved config" in r.stderr
    r = _run("render", str(tmp_path / "run"), "--preset", "bullet", "--out", str(tmp_path / "shot"))
    assert r.returncode == 2 and "no checkpoint" in r.stderr


def test_progress_in_a_log_is_a_line_a_stage_and_a_tenth(capsys):
    """Not a terminal (a log, CI): a line when a stage starts and one each further tenth, not one per report; a
    4-minute training used to show a single line."""
    from bullettime.bars import Bar

    bar = Bar("train")
    for step in range(0, 1001, 5):  # 201 reports, as a long stage sends them
        bar("train", step / 1000, f"step {step} of 1000")
    bar("render", 0.0, "starting")
    bar.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0] == "[  0%] train: step 0 of 1000"
    assert [line.split("]")[0] for line in lines[1:11]] == [f"[{10 * k:3d}%" for k in range(1, 11)]
    assert lines[11:] == ["[  0%] render: starting"]
