"""Presets and overrides: the paper's settings where the paper gives them, JSON round trips, clear errors."""
from __future__ import annotations

import dataclasses

import pytest

from nsff_core.config import TRAINING_PRESETS, Config, apply_overrides, describe, preset


def test_paper_presets_match_the_paper():
    for name in ("nsff-paper", "rfct-paper"):
        cfg = preset(name)
        for f in (cfg.model.static, cfg.model.dynamic):
            assert (f.depth, f.width) == (8, 256)
        assert cfg.model.samples == 128 and cfg.train.rays == 1024
        assert (cfg.train.lr, cfg.train.lr_final) == (5e-4, 8e-5)
    nsff, rfct = preset("nsff-paper"), preset("rfct-paper")
    assert not nsff.model.kernel.enabled and nsff.loss.cycle > 0 and nsff.loss.dy == 0 and nsff.loss.ds == 0
    assert rfct.model.kernel.enabled and rfct.model.kernel.points == 5 and rfct.loss.cycle == 0
    assert rfct.loss.dy > 0 and rfct.loss.ds > 0


def test_cpu_presets_differ_from_nsff_only_by_the_rfct_switches():
    nsff, rfct = preset("nsff-cpu").to_json(), preset("rfct-cpu").to_json()
    diff = {(sec, k) for sec in ("model", "loss", "train") for k in nsff[sec] if nsff[sec][k] != rfct[sec][k]}
    assert diff == {("model", "kernel"), ("loss", "cycle"), ("loss", "dy"), ("loss", "ds")}


def test_json_round_trip_and_save(tmp_path):
    for name in TRAINING_PRESETS:
        cfg = preset(name)
        assert Config.from_json(cfg.to_json()) == cfg
    cfg = apply_overrides(preset("rfct-cpu"), ["loss.dy=0.05", "model.kernel.enabled=false", "train.steps=7"])
    cfg.save(tmp_path / "config.json")
    back = Config.load(tmp_path / "config.json")
    assert back == cfg and back.loss.dy == 0.05 and back.model.kernel.enabled is False and back.train.steps == 7


@pytest.mark.parametrize("bad, message", [
    ("loss.nope=1", "unknown config key 'loss.nope'"),
    ("nope.dy=1", "unknown config section"),
    ("loss.dy", "key=value"),
    ("train.steps=ten", "expected a int"),
    ("model.kernel.enabled=maybe", "expected a bool"),
    ("model.static.width=100000000", "between 4 and 1024"),
    ("train.rays=1000000000", "between 1 and 65536"),
    ("train.checkpoint_every=0", "between 1 and"),
    ("loss.dy=-1", "between 0 and"),
    ("model.proposal.importance=1.5", "between 0 and 1"),
    ("model.dynamic.encoding=hash", "choose one of frequency, planes, deform"),
    ("preset=nsff-paper", "cannot be overridden"),
])
def test_bad_overrides_say_what_is_wrong(bad, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(preset("nsff-cpu"), [bad])


def test_every_config_key_has_its_bounds_and_every_preset_keeps_within_them():
    """A new key must be given its range (or choices) in RANGES / CHOICES, and no preset's value lies outside."""
    for name in TRAINING_PRESETS:
        for key, value in _leaves(preset(name)):
            if key == "preset":
                continue
            apply_overrides(preset(name), [f"{key}={str(value).lower() if isinstance(value, bool) else value}"])


def test_describe_lists_every_key_with_what_an_override_may_set():
    """`bullettime config`: each row's stated bounds are the ones apply_overrides enforces."""
    import subprocess
    import sys

    cfg = preset("rfct-fast")
    rows = describe(cfg)
    assert len(rows) == len({k for k, _, _ in rows}) == len(list(_leaves(cfg)))
    for key, value, allowed in rows:
        if " to " in allowed:
            lo, hi = (type(value)(float(x)) for x in allowed.split(" to "))
            apply_overrides(preset("rfct-fast"), [f"{key}={lo}", f"{key}={hi}"])  # the stated ends are allowed
            with pytest.raises(ValueError, match="must be between"):  # ... and just past them is not
                apply_overrides(preset("rfct-fast"), [f"{key}={hi * 2 + 1}"])
        elif " | " in allowed:
            assert value in allowed.split(" | ")
    out = subprocess.run([sys.executable, "-m", "bullettime.cli", "config", "--preset", "nsff-paper"],
                         capture_output=True, text=True, check=True).stdout
    rays = next(line for line in out.splitlines() if line.startswith("train.rays "))
    assert rays.split()[2] == str(preset("nsff-paper").train.rays) and "1 to 65536" in rays
    assert rays.endswith("# rays per step, all from one random frame (official NSFF)")  # the field's comment


def test_every_key_says_what_it_means_from_its_fields_comment():
    from nsff_core.config import key_help

    helps = key_help(preset("rfct-fast"))
    assert set(helps) == {k for k, _ in _leaves(preset("rfct-fast"))} - {"preset"}
    assert helps["model.kernel.lr"].startswith("the kernel's own learning rate (Deblur-NeRF's 5e-4)")  # lines above
    assert helps["model.kernel.lr"].endswith("whatever rate the fields' grids take")
    assert helps["loss.dy"] == "b3 on L_dy (eq. 14)"  # the comment beside it


def _leaves(obj, prefix=""):
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _leaves(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", v


def test_unknown_preset_lists_the_choices():
    with pytest.raises(ValueError, match="rfct-cpu"):
        preset("rfct-fastest")
    with pytest.raises(ValueError, match="unknown config keys"):
        Config.from_json({"preset": "x", "colour": 1})


def test_schedule_follows_the_clip_length():
    from nsff_core.config import resolve_schedule

    for n, d in ((10, 30_000), (36, 36_000), (400, 250_000)):  # official: 1000 * min(max(30, N), 250)
        cfg = resolve_schedule(preset("nsff-paper"), n)
        assert cfg.loss.data_decay_steps == d and cfg.loss.pho_share_step == d
    cpu = resolve_schedule(preset("rfct-cpu"), 36)  # explicit values are kept
    assert cpu.loss.data_decay_steps == 1500 and cpu.loss.pho_share_step == 1500


def test_configs_and_overrides_of_the_flat_encoding_keys_still_read():
    """Each encoding's knobs moved into its own section (`model.static.planes.features`, was `plane_features`):
    a config.json or checkpoint saved before, and an override written for it, mean what they meant."""
    fast = preset("rfct-fast")
    old = fast.to_json()
    for section in ("static", "dynamic", "proposal"):
        flat = old["model"][section]
        for k, v in flat.pop("planes").items():
            flat[f"plane_{k}"] = v
        for k, v in flat.pop("hash", {}).items():
            flat[f"hash_{k}"] = v
    old["model"]["static"]["plane_features"] = 12
    back = Config.from_json(old)
    assert back.model.static.planes.features == 12
    assert dataclasses.replace(back.model, static=fast.model.static) == fast.model
    cfg = apply_overrides(preset("rfct-fast"), ["model.dynamic.plane_min_res=64", "model.proposal.plane_scales=3",
                                                "model.static.hash_levels=8"])
    assert (cfg.model.dynamic.planes.min_res, cfg.model.proposal.planes.scales, cfg.model.static.hash.levels) == \
        (64, 3, 8)
    with pytest.raises(ValueError, match="between 1 and 6"):  # bounds of the new key
        apply_overrides(preset("rfct-fast"), ["model.static.plane_scales=9"])
    with pytest.raises(ValueError, match="unknown config key"):  # the proposal never had a hash grid
        apply_overrides(preset("rfct-fast"), ["model.proposal.hash_levels=8"])


def test_a_config_saved_with_a_retired_key_still_reads():
    """`subject.min_fraction` (the motion masks' subjects, no longer drawn) in a run's config.json is dropped on
    reading; any other unknown key is still refused."""
    old = preset("rfct-fast").to_json()
    old["subject"]["min_fraction"] = 0.002
    assert Config.from_json(old) == preset("rfct-fast")
    old["subject"]["min_fractions"] = 0.002
    with pytest.raises(ValueError, match="unknown config keys"):
        Config.from_json(old)


def test_an_override_of_a_retired_key_is_ignored():
    """A stored scene's override list written when `subject.min_fraction` meant something still applies."""
    cfg = apply_overrides(preset("rfct-fast"), ["subject.min_fraction=0.01", "loss.dy=0.02"])
    assert cfg.loss.dy == 0.02 and dataclasses.replace(cfg, loss=preset("rfct-fast").loss) == preset("rfct-fast")
