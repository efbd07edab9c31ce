"""Shared fixtures: one synthetic capture and its prepared scene per test session; the real data in ../shared."""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest
from filelock import FileLock

from nsff_core.prepare.pipeline import PrepareOptions, prepare
from nsff_core.synthetic import SyntheticConfig, generate

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

# prepare takes the best depth model of the local model store by default: the suite runs with an empty store of
# its own (a developer's installed models must not change its figures), and the processes it starts inherit it;
# the tests of the store set their own
os.environ["BULLETTIME_MODELS"] = tempfile.mkdtemp(prefix="bullettime-test-models-")
atexit.register(shutil.rmtree, os.environ["BULLETTIME_MODELS"], ignore_errors=True)

# pytest-xdist runs one test process a core (pyproject's addopts): each, and the processes its tests start, gets
# its share of the cores, or two processes' torch thread pools fight over each core
_PROCESSES = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _PROCESSES > 1:
    import torch

    _THREADS = max(1, (os.cpu_count() or 1) // _PROCESSES)
    os.environ.setdefault("OMP_NUM_THREADS", str(_THREADS))
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def shared_data(rel: str) -> Path:
    """A path under ../shared/data, or skip the test saying what is missing."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"real test data {p} is absent (see ../shared/data/README.md)")
    return p


def shared_capture(tmp_path_factory, worker_id: str, name: str, cfg: SyntheticConfig) -> Path:
    """A synthetic capture made once for the whole run: the test processes pytest-xdist starts share it (the
    first to ask generates it under a file lock, the others wait and read it; pytest-xdist's recipe for
    session fixtures), one process alone makes its own."""
    if worker_id == "master":
        out = tmp_path_factory.mktemp(name) / "capture"
        generate(out, cfg)
        return out
    out = tmp_path_factory.getbasetemp().parent / name / "capture"  # the run's folder, above each process's
    out.parent.mkdir(exist_ok=True)
    with FileLock(str(out.parent / "lock")):
        if not (out / "meta.json").exists():  # generate writes it last
            shutil.rmtree(out, ignore_errors=True)  # what a process killed mid-way left
            generate(out, cfg)
    return out


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory, worker_id) -> Path:
    return shared_capture(tmp_path_factory, worker_id, "synthetic", SyntheticConfig())


@pytest.fixture(scope="session")
def synthetic_scene(synthetic, tmp_path_factory) -> tuple[Path, dict]:
    """The synthetic clip prepared from the video alone (poses by COLMAP)."""
    out = tmp_path_factory.mktemp("prepared") / "scene"
    report = prepare(synthetic / "clip.mp4", out, PrepareOptions())
    return out, report


# a clip small enough for the service tests: prepares from the video alone in seconds
# (its video and its frames' truth: none of them looks at held-out views or a blurred variant)
SMALL_CLIP = SyntheticConfig(width=160, height=90, frames=16, held_out_every=0, orbit_frames=0, blur_subframes=0)


@pytest.fixture(scope="session")
def small_clip(tmp_path_factory, worker_id) -> Path:
    return shared_capture(tmp_path_factory, worker_id, "small_clip", SMALL_CLIP) / "clip.mp4"


@pytest.fixture
def small_disk(tmp_path):
    """A real 4 MiB filesystem (tmpfs): the disk-full paths, tested without pretending."""
    import subprocess

    d = tmp_path / "small_disk"
    d.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN)")
    yield d
    subprocess.run(["umount", "-l", str(d)], check=False)


# `./bootstrap.sh test` runs the suite in two phases (BULLETTIME_TEST_PHASE): the tests marked `timed` assert
# latencies, which another test process's training on the other core pushes past their bounds (CI: /healthz p90
# 109 ms against 100), so they run after the rest, alone; unset, everything runs
PHASES = {"untimed": False, "timed": True}


def pytest_collection_modifyitems(config, items):
    """The phase's tests only; the files marked `long` first, in their own order, then the rest: with one test
    process a core, a file of minutes started last would leave the other processes idle while it ends."""
    phase = os.environ.get("BULLETTIME_TEST_PHASE")
    if phase:
        if phase not in PHASES:
            raise pytest.UsageError(f"BULLETTIME_TEST_PHASE={phase!r}: use one of {', '.join(PHASES)}, or unset it")
        timed = {item: item.get_closest_marker("timed") is not None for item in items}
        config.hook.pytest_deselected(items=[item for item in items if timed[item] != PHASES[phase]])
        items[:] = [item for item in items if timed[item] == PHASES[phase]]
    items.sort(key=lambda item: item.get_closest_marker("long") is None)  # a stable sort
