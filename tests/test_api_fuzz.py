"""Schemathesis over /openapi.json against a real stack (redis-server, uvicorn): generated and mutated
requests to every operation (50 examples each and phase, a count, not a time), with a real
scene and render behind the ids, must get no server error and no status the spec does not list."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from tests.stack import Stack, upload

pytestmark = pytest.mark.service


def test_no_server_error_and_no_undocumented_status(tmp_path, small_clip):
    st = shutil.which("st", path=os.path.dirname(sys.executable))
    if st is None:
        pytest.skip("schemathesis is not installed (the test extra: pip install -e '.[test]')")
    s = Stack(tmp_path, BULLETTIME_MAX_ACTIVE_JOBS="100000", BULLETTIME_RATE_LIMIT_PER_MINUTE="1000000")
    try:
        key, _ = s.create_key("fuzz")
        with s.client(key) as c:
            scene = upload(c, small_clip).json()["id"]
            render = c.post(f"/v1/scenes/{scene}/renders",
                            json={"preset": {"name": "bullet", "frames": 4}}).json()["id"]
        (tmp_path / "schemathesis.toml").write_text(
            f'[parameters]\n"path.scene_id" = "{scene}"\n"path.render_id" = "{render}"\n')
        run = subprocess.run(
            [st, "--config-file", str(tmp_path / "schemathesis.toml"), "run", f"{s.url}/openapi.json",
             "-H", f"X-API-Key: {key}", "--checks", "not_a_server_error,status_code_conformance",
             "--max-examples", "50", "--workers", "1", "--seed", "1", "--no-color",
             "--suppress-health-check", "all"],
            cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False)
        assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
        assert "passed" in run.stdout and "failed" not in run.stdout.split("SUMMARY")[-1], run.stdout[-4000:]
        assert "Traceback" not in s.log("api")
    finally:
        s.close()
