"""The typed options a scene or render record carries between the service and the workers (worker/specs.py)."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from nsff_core.prepare.options import FrameSelection
from service.schemas import RenderRequest, SceneOptions
from worker.specs import SECONDS_PER_STEP_BOUND, RenderSpec, SceneSpec


def test_a_scenes_options_round_trip_through_its_record_and_keep_the_label_and_webhook_out():
    opts = SceneOptions(name="take 1", webhook_url="https://example.com/hook", fps=12, height=0, max_frames=40,
                        train_steps=500, config=["loss.dy=0.02"])
    stored = opts.spec().model_dump(mode="json")
    assert "name" not in stored and "webhook_url" not in stored
    back = SceneSpec.model_validate(stored | {"a_later_key": 1})  # a newer record's keys are ignored
    assert back == opts.spec()
    sel = back.prepare_options().selection
    assert (sel.fps, sel.max_frames, sel.height) == (12, 40, None)  # height 0: the source size
    assert back.prepare_options().force  # a retried attempt redoes what an earlier one left


def test_the_defaults_are_nsff_cores_and_the_training_length_falls_back_to_the_servers():
    spec = SceneSpec()
    assert spec.height == FrameSelection.height
    assert spec.training_length(7.5) == (None, 7.5)
    assert spec.train_budget_s(7.5) == 450.0
    assert SceneSpec(train_minutes=2).training_length(7.5) == (None, 2)
    steps = SceneSpec(train_steps=300)
    assert steps.training_length(7.5) == (300, None)
    assert steps.train_budget_s(7.5) == 300 * SECONDS_PER_STEP_BOUND


def test_the_api_refuses_what_a_record_would_not_hold():
    with pytest.raises(ValidationError, match="extra"):
        SceneOptions(bogus=1)  # the request is strict, the record reader lenient
    with pytest.raises(ValidationError, match="not both"):
        SceneSpec(train_minutes=1, train_steps=10)
    with pytest.raises(ValidationError, match="KEY=VALUE"):
        SceneSpec(config=["loss.dy"])
    with pytest.raises(ValidationError, match="after start"):
        SceneSpec(start=3, end=2)


def test_a_renders_spec_names_its_shot_and_frame_count():
    req = RenderRequest(preset={"name": "slowmo", "frames": 24, "time": 0.2}, samples=16, label="preview")
    stored = req.spec().model_dump(mode="json") | {"id": "rnd_0", "state": "queued", "scene_id": "scn_0"}
    spec = RenderSpec.model_validate(stored)
    shot = spec.preset.shot()
    assert (shot.name, shot.frames, shot.time, shot.time_end) == ("slowmo", 24, 0.2, None)
    assert (spec.mode, spec.samples, spec.label, spec.frames()) == ("full", 16, "preview", 24)
    assert RenderSpec(preset={"name": "replay"}).frames() is None  # as many as the scene has
    assert RenderSpec().frames() is None  # a posted camera path: counted from the path
