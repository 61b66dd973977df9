"""The experiment drivers' pooling of result JSONs and closed_loop.py's target check."""

import dataclasses
import json
import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))

import closed_loop  # noqa: E402
from pooling import pool_rows  # noqa: E402


def _row(scene, method, psnr, coverage=0.95, collisions=0, s=1.5, finished=True):
    r = dict(scene=scene, method=method, psnr=psnr, coverage=coverage, collisions=collisions, compute_per_step_s=s)
    if finished:
        r["plan_per_step_s"] = 0.1
    return r


def _write(tmp_path, tag, rows, budget=300.0, seed=0):
    with open(tmp_path / f"closed_loop{tag}.json", "w") as f:
        json.dump({"settings": {"budget": budget, "seed": seed}, "rows": rows}, f)


def test_pool_rows_first_row_wins_filters_and_checks_settings(tmp_path):
    _write(tmp_path, "_a", [_row("room0", "frontier", 20.0), _row("room1", "frontier", 19.0, finished=False)])
    _write(tmp_path, "_b", [_row("room0", "frontier", 99.0), _row("room0", "gt", 22.0)])
    mine = [_row("room2", "frontier", 18.0)]
    settings = {"budget": 300.0, "seed": 0}
    rows = pool_rows(mine, str(tmp_path), "closed_loop", ["_a", "_b"], settings, ("budget", "seed"),
                     finished=lambda r: "plan_per_step_s" in r, source_key="from")
    assert [(r["scene"], r["method"], r["psnr"], r.get("from")) for r in rows] == [
        ("room2", "frontier", 18.0, None), ("room0", "frontier", 20.0, "_a"), ("room0", "gt", 22.0, "_b")]
    assert "from" not in mine[0]  # the caller's rows are not touched
    _write(tmp_path, "_c", [_row("room0", "fisherrf", 21.0)], budget=150.0)
    with pytest.raises(SystemExit, match="_c.*budget"):
        pool_rows([], str(tmp_path), "closed_loop", ["_c"], settings, ("budget", "seed"))


def test_closed_loop_targets_per_scene():
    rows = [_row("room0", "rtguide_per_step_commit_d8", 25.0, coverage=0.91, s=2.5),
            _row("room0", "frontier", 24.5), _row("room0", "fisherrf", 23.0),
            _row("room1", "rtguide_per_step_commit_d8", 30.0, coverage=0.89, collisions=1, s=1.0),
            _row("room1", "fisherrf", 20.0),
            _row("room2", "rtguide_per_step_commit_d8", 28.0), _row("room2", "gt", 27.0)]
    args = SimpleNamespace(primary=None, methods=["rtguide_per_step_commit_d8", "frontier", "fisherrf", "gt"])
    t = closed_loop.targets(rows, args)
    assert t["primary"] == "rtguide_per_step_commit_d8"
    room0, room1, room2 = (t["scenes"][k] for k in ("room0", "room1", "room2"))
    assert room0["psnr_margin"] == pytest.approx(0.5) and room0["baselines"] == ["fisherrf", "frontier"]
    assert room0["met"] == dict(psnr=False, coverage=True, collisions=True, s_per_step=False)
    assert room1["psnr_margin"] == pytest.approx(10.0)
    assert room1["met"] == dict(psnr=True, coverage=False, collisions=False, s_per_step=True)
    assert room2["psnr_margin"] is None and room2["met"]["psnr"] is None  # GT is no explorer
    note = closed_loop.targets_note(rows, args)
    assert "met on 1 of 2 scenes" in note and "coverage >= 0.9: met on 2 of 3 scenes" in note
    assert closed_loop.targets([r for r in rows if r["method"] == "gt"], args) is None
    # Any variant of the explorers' policies is a baseline, e.g. FisherRF with another distance scale.
    t = closed_loop.targets(rows + [_row("room2", "fisherrf_d8", 27.5)], args)
    assert t["scenes"]["room2"]["psnr_margin"] == pytest.approx(0.5)
    assert t["scenes"]["room2"]["baselines"] == ["fisherrf_d8"]


def test_closed_loop_run_resumes_from_its_checkpoint(tmp_path, monkeypatch, capsys):
    import dataclasses

    from rtguide_jax import explore, sim

    # Expansions, not wall time, bound the planner, so the runs are deterministic.
    cfg = explore.ExploreConfig(width=48, height=36, test_views=2, coverage_samples=500, accuracy_samples=5000,
                                planner=dataclasses.replace(explore.ExploreConfig().planner, time_limit=1e9,
                                                            max_expansions=300))
    scene = sim.make_scene("apartment3")
    through, ex = closed_loop.run_one(scene, "apartment3", "m", SimpleNamespace(
        out=str(tmp_path / "through"), budget=5.0, seed=2, checkpoint_every=0), cfg)
    # The run's folder keeps its map and path: the saved map, evaluated afresh, gives the row's
    # image metrics (same test poses), and the path is the explorer's log.
    from rtguide_jax import io as rio, report

    folder = tmp_path / "through" / "closed_loop_runs" / "apartment3_m"
    closed_loop.save_run(str(folder), ex, through)
    saved = json.loads((folder / "metrics.json").read_text())  # what rtguide evaluate reads back
    assert (saved["scene"], saved["seed"], saved["psnr"]) == ("apartment3", 2, through["psnr"])
    again = report.evaluate_map(rio.read_ply(str(folder / "map.ply")), scene, seed=2, n_views=2, width=48, height=36)
    for key in ("psnr", "ssim", "depth_rmse", "n_gaussians"):
        assert again[key] == pytest.approx(through[key], rel=1e-3, abs=1e-3), key
    traj = np.loadtxt(folder / "trajectory.csv", delimiter=",", skiprows=1, usecols=(1, 2))
    np.testing.assert_allclose(traj, [[r["x"], r["y"]] for r in ex.log], atol=1e-6)
    assert (folder / "topdown.png").stat().st_size > 0
    args = SimpleNamespace(out=str(tmp_path / "split"), budget=5.0, seed=2, checkpoint_every=2)
    ckpt = tmp_path / "split" / "closed_loop_runs" / "apartment3_m" / "checkpoint"
    step = explore.Explorer.step

    def killed_after(n):
        def stepper(self):
            if self.step_count == n:
                raise KeyboardInterrupt
            return step(self)
        return stepper

    monkeypatch.setattr(explore.Explorer, "step", killed_after(3))
    with pytest.raises(KeyboardInterrupt):
        closed_loop.run_one(scene, "apartment3", "m", args, cfg)
    assert json.loads((ckpt / "state.json").read_text())["step"] == 2  # the last one written
    # Another configuration does not take the checkpoint (killed before its own first one, it
    # leaves it as it was).
    monkeypatch.setattr(explore.Explorer, "step", killed_after(1))
    with pytest.raises(KeyboardInterrupt):
        closed_loop.run_one(scene, "apartment3", "m", args, dataclasses.replace(cfg, target_hysteresis=0.0))
    assert "other settings; starting afresh" in capsys.readouterr().out
    monkeypatch.setattr(explore.Explorer, "step", step)
    resumed, ex = closed_loop.run_one(scene, "apartment3", "m", args, cfg)
    assert "resumed at step 2" in capsys.readouterr().out
    assert resumed["resumed"] and not ckpt.exists()  # the finished run's checkpoint is gone
    assert len(ex.history) == through["steps"] and ex.history[0]["step"] == 1
    for key in ("psnr", "coverage", "n_gaussians", "collisions", "sim_time_s"):
        assert resumed[key] == pytest.approx(through[key], rel=1e-4, abs=1e-4), key


def test_a_checkpoint_key_ignores_only_the_first_capacity():
    """Checkpoints made before ExploreConfig.capacity existed (session 16) still resume: the key is
    the config's repr without that field, and every other field still tells two configs apart."""
    from rtguide_jax import explore

    cfg = explore.ExploreConfig(**closed_loop.METHODS["frontier"])
    assert closed_loop._config_key(cfg) == repr(cfg).replace(f"capacity={cfg.capacity!r}, ", "")
    assert "capacity" not in closed_loop._config_key(cfg)
    bigger = dataclasses.replace(cfg, capacity=4 * cfg.capacity)
    assert closed_loop._config_key(bigger) == closed_loop._config_key(cfg)
    assert closed_loop._config_key(dataclasses.replace(cfg, iterations=cfg.iterations + 1)) != closed_loop._config_key(cfg)
