"""The deployment files (docker/): the compose files as compose reads them, and docker/check.sh's whole run
(images built, the stack driven over HTTP) where a Docker daemon answers and it is asked for: it takes about
10 minutes with the images cached and more without, outside the suite's budget, so it is run by hand at each
change to docker/ (docker/README.md)."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import shared_data

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def _compose() -> list[str]:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("neither 'docker compose' nor docker-compose is installed (apt-get install docker-compose)")


def test_the_offline_stack_is_compose_yaml_with_stand_in_images():
    """check.sh runs compose.yaml itself: the offline file only swaps the public images for the stand-ins and
    lets the CPU worker take the gpu queue; every other setting a studio gets is the one checked."""
    import yaml  # the test extra

    cmd = [*_compose(), "-f", str(DOCKER / "compose.yaml")]
    plain = yaml.safe_load(subprocess.run([*cmd, "config"], capture_output=True, text=True, check=True).stdout)
    offline = yaml.safe_load(subprocess.run([*cmd, "-f", str(DOCKER / "compose.offline.yaml"), "config"],
                                            capture_output=True, text=True, check=True).stdout)
    assert offline["services"].keys() == plain["services"].keys()
    changed = {name: {k for k in svc.keys() | plain["services"][name].keys()
                      if svc.get(k) != plain["services"][name].get(k)}
               for name, svc in offline["services"].items()}
    assert changed == {"redis": {"image"}, "s3": {"image"}, "bucket": set(), "api": set(), "worker-gpu": set(),
                       "worker-cpu": {"command"}}
    assert offline["services"]["worker-cpu"]["command"][-1] == "cpu,gpu"
    # the images check.sh builds are the ones compose runs
    assert {svc["image"] for svc in offline["services"].values()} == {
        "bullettime-api", "bullettime-worker", "bullettime-stores"}


def test_check_script_passes():
    if os.environ.get("BULLETTIME_DOCKER_CHECK") != "1":
        pytest.skip("docker/check.sh builds three images and runs the stack (about 10 minutes): set "
                    "BULLETTIME_DOCKER_CHECK=1 to run it here; it is run by hand at each change to docker/")
    clip = shared_data("clips/skate.mp4")
    p = subprocess.run([str(DOCKER / "check.sh"), str(clip)], capture_output=True, text=True, timeout=3600)
    assert p.returncode == 0, p.stdout[-4000:] + p.stderr[-4000:]
    assert "stack check passed" in p.stdout
