"""The settings tree: one source for flags, checkpoints, resume checks and run keys; old checkpoints migrate."""

import argparse
import json
import os

import numpy as np
import pytest

from rtguide_jax import explore, io as rio, sim
from rtguide_jax.explore import checkpoint, config
from configs import SMALL

DATA = os.path.join(os.path.dirname(__file__), "data", "v1_checkpoints")


def test_every_flag_sets_a_setting_and_defaults_to_the_config():
    default = explore.ExploreConfig()
    parser = argparse.ArgumentParser()
    config.add_flags(parser)
    args = parser.parse_args([])
    assert config.from_flags(args) == default  # no flag given: the dataclasses' defaults
    for f in config.FLAGS:
        config.get(default, f.path)  # every flag names a real setting
        value = f.choices[-1] if f.choices else f.type("off") if f.path == "evaluation.lpips" else f.type(7)
        cfg = config.from_flags(parser.parse_args([f.flag, str(value)]))
        assert config.get(cfg, f.path) == value
        assert config.differences(config.to_dict(default), cfg) == ([] if config.get(default, f.path) == value
                                                                     else [f.path])
        assert config.flag_of(f.path) == f.flag


def test_config_round_trips_through_json_and_keys_follow_settings():
    cfg = config.replace(config.replace(SMALL, "planner.time_limit", float("inf")), "guidance.links", "straight")
    back = config.from_dict(json.loads(json.dumps(config.to_dict(cfg))))
    assert back == cfg and isinstance(back.planner.check_heights, tuple)
    assert config.run_key(cfg) == config.run_key(back)
    assert config.run_key(cfg) != config.run_key(SMALL)
    assert config.run_key(config.replace(cfg, "capacity", 1 << 12)) == config.run_key(cfg)  # the first capacity: not a key
    assert config.differences(config.to_dict(cfg), SMALL) == ["guidance.links", "planner.time_limit"]
    assert config.differences(config.to_dict(cfg), config.replace(cfg, "shard", True)) == []  # speed only
    with pytest.raises(ValueError, match="unknown setting 'planner.speed'"):
        config.from_dict({"planner": {"speed": 1.0}})


def test_a_version_1_config_migrates_with_the_defaults_of_its_time():
    flat = {"seed": 0, "policy": "frontier", "uncertainty_rule": "displacement", "target_hysteresis": 0.0}
    d = config.flatten(config.from_v1(flat))
    assert d["policy"] == "frontier" and d["uncertainty.rule"] == "displacement" and d["commitment.hysteresis"] == 0.0
    # Not saved in that checkpoint: the value it was made with, not today's default.
    for key, value in config.V1_MISSING.items():
        assert d[config.V1_KEYS[key]] == value
    _, meta = checkpoint.migrate({}, {"config": flat, "step": 1})
    assert meta["version"] == checkpoint.VERSION and meta["seed"] == 0 and meta["policy"] == {}
    with pytest.raises(ValueError, match="newer"):
        checkpoint.migrate({}, {"version": checkpoint.VERSION + 1})


@pytest.mark.parametrize("policy", ["rtguide", "fisherrf"])
def test_a_version_1_checkpoint_resumes_where_its_code_went(policy):
    """Checkpoints written by the explorer before the settings tree (tests/data/v1_checkpoints, made
    at 3 simulated s with the code of that time, and its own trajectory on to 5 s) load through the
    migration; RT-GuIDE, unchanged since, goes on along the same path; FisherRF (whose frontier
    grid has other ranges since, and which no longer keeps a Hessian) gets its grid back and runs on."""
    arrays, meta = rio.load_checkpoint(os.path.join(DATA, policy, "checkpoint"))
    assert "version" not in meta and "target" in meta  # the old layout
    # That code checked the executed segment against the map only, every Gaussian at 3 r: the
    # migrated config says so, and the run goes on with those settings.
    migrated = config.flatten(checkpoint.migrate(arrays, meta)[1]["config"])
    assert migrated["first_segment"] == "map" and migrated["planner.footprint_reach"] is False
    cfg = config.replace(config.replace(SMALL, "policy", policy), "capacity", 4096)
    cfg = config.replace(config.replace(cfg, "first_segment", "map"), "planner.footprint_reach", False)
    ex = explore.Explorer(sim.make_scene("apartment3"), cfg, seed=5)
    ex.load_state_dict(arrays, meta)
    assert ex.step_count == meta["step"]
    if policy == "fisherrf":
        np.testing.assert_array_equal(ex.policy.floor.grid, arrays["frontier_grid"])
        ex.run(5.0)
        assert ex.sim_time >= 5.0 or ex.finished
        return
    ex.run(5.0)
    with open(os.path.join(DATA, policy, "log_after.json")) as f:
        want = np.asarray(json.load(f))
    got = np.array([[r["x"], r["y"], r["theta"]] for r in ex.log])
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_a_version_2_config_without_later_settings_gets_the_values_it_ran_with():
    """A version-2 checkpoint saved before ``first_segment`` and ``planner.footprint_reach``
    existed migrates to the values its code had ("map", False): resuming it under today's
    defaults names exactly those two settings."""
    saved = config.to_dict(SMALL)
    del saved["first_segment"], saved["planner"]["footprint_reach"]
    _, meta = checkpoint.migrate({}, {"version": checkpoint.VERSION, "config": saved})
    flat = config.flatten(meta["config"])
    assert flat["first_segment"] == "map" and flat["planner.footprint_reach"] is False
    assert config.differences(meta["config"], SMALL) == ["first_segment", "planner.footprint_reach"]
    assert config.differences(config.to_dict(SMALL), SMALL) == []  # a complete config is left as it is
    assert config.fill_v2(config.to_dict(SMALL)) == config.to_dict(SMALL)
