"""The closed loop end to end, resume, the CLI's errors, and the PLY round trip."""

import dataclasses
import json
import math
import os
import subprocess
import sys
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import cli, explore, io as rio, sim
from rtguide_jax.explore import config
from rtguide_jax.plan import graph, search
from rtguide_jax.policies import Commitment, RTGuide
from rtguide_jax.policies import rtguide as rtguide_policy
from rtguide_jax.policies.base import Decision
from configs import SMALL
from reference import brute_dijkstra


def test_short_run_explores_without_collisions(tmp_path):
    scene = sim.make_scene("apartment3")
    ex = explore.Explorer(scene, SMALL, seed=1)
    ex.run(6.0)
    assert ex.sim_time >= 6.0 and ex.collisions == 0 and ex.step_count >= 2
    assert int(np.asarray(ex.mapper.gaussians.num_active())) > 500
    xy = np.array([[r["x"], r["y"]] for r in ex.log])
    assert np.all(scene.is_free(xy, SMALL.robot_radius))
    result, _ = ex.evaluate()
    for key in ("psnr", "ssim", "lpips", "depth_rmse", "coverage", "collisions", "sim_time_s", "steps", "n_gaussians"):
        assert key in result


@pytest.mark.parametrize("hysteresis", [0.0, 10.0])
def test_resume_equals_running_through(tmp_path, hysteresis):
    scene = sim.make_scene("apartment3")
    # With the commitment on, a progress no step can make gives every target up after two steps:
    # the checkpoint then holds a target and a given-up one.  A strong commitment (10: a new
    # viewpoint must be 11x better) holds each target until it is given up, with the distance
    # scale of 4 m and of 8 m alike (with 0.5 and 8 m the targets changed before any was given up).
    cfg = config.from_dict({"commitment": {"hysteresis": hysteresis, "patience": 2, "progress": 10.0}}, SMALL)
    straight = explore.Explorer(scene, cfg, seed=2).run(9.0)
    first = explore.Explorer(scene, cfg, seed=2).run(7.0)
    arrays, meta = first.state_dict()
    if hysteresis:
        assert meta["policy"]["target"] is not None and meta["policy"]["abandoned"]  # both cross the checkpoint
    rio.save_checkpoint(str(tmp_path / "ck"), arrays, meta)
    arrays, meta = rio.load_checkpoint(str(tmp_path / "ck"))
    resumed = explore.Explorer(scene, cfg, seed=2)
    resumed.load_state_dict(arrays, meta)
    resumed.run(9.0)
    a = np.array([[r["x"], r["y"], r["theta"]] for r in straight.log])
    b = np.array([[r["x"], r["y"], r["theta"]] for r in resumed.log])
    np.testing.assert_allclose(a, b, atol=1e-5)
    np.testing.assert_allclose(np.asarray(straight.mapper.gaussians.means), np.asarray(resumed.mapper.gaussians.means), atol=1e-5)


def test_checkpoint_loads_no_pickle_and_survives_a_partial_write(tmp_path):
    folder = str(tmp_path / "ck")
    rio.save_checkpoint(folder, {"a": np.arange(3)}, {"step": 1})
    # A crash while writing the next checkpoint leaves a temp file and the old state intact.
    with open(os.path.join(folder, ".tmp-partial"), "wb") as f:
        f.write(b"\x00garbage")
    arrays, meta = rio.load_checkpoint(folder)
    assert meta["step"] == 1 and np.array_equal(arrays["a"], np.arange(3))


def test_ply_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    g = rg.Gaussians.create(rng.normal(size=(50, 3)), rng.uniform(0.01, 0.2, 50), rng.uniform(0, 1, (50, 3)), rng.uniform(0.1, 0.9, 50))
    g = dataclasses.replace(g, active=g.active.at[3].set(0.0)).with_capacity(64)
    path = str(tmp_path / "map.ply")
    assert rio.write_ply(path, g) == 49
    back = rio.read_ply(path)
    keep = np.asarray(g.active) > 0.5
    for f in ("means", "log_radii", "logit_opacities"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(g, f))[keep])
    np.testing.assert_allclose(np.asarray(back.colors), np.asarray(g.colors)[keep], atol=1e-6)
    head = open(path, "rb").read(2000).split(b"end_header")[0].decode()
    for prop in rio.PLY_PROPERTIES:
        assert f"property float {prop}\n" in head


def test_bad_ply_files_fail_before_allocating(tmp_path):
    good = str(tmp_path / "g.ply")
    g = rg.Gaussians.create(np.zeros((4, 3)), np.full(4, 0.1), np.zeros((4, 3)), np.full(4, 0.5))
    rio.write_ply(good, g)
    data = open(good, "rb").read()
    lying = data.replace(b"element vertex 4", b"element vertex 400000000")
    (tmp_path / "lying.ply").write_bytes(lying)
    with pytest.raises(ValueError, match="vertices"):
        rio.read_ply(str(tmp_path / "lying.ply"))
    (tmp_path / "missing.ply").write_bytes(data.replace(b"property float opacity\n", b"property float opacitx\n"))
    with pytest.raises(ValueError, match="missing properties"):
        rio.read_ply(str(tmp_path / "missing.ply"))
    nan = bytearray(data)
    end = data.index(b"end_header\n") + len(b"end_header\n")
    nan[end:end + 4] = np.float32(np.nan).tobytes()
    (tmp_path / "nan.ply").write_bytes(bytes(nan))
    with pytest.raises(ValueError, match="NaN"):
        rio.read_ply(str(tmp_path / "nan.ply"))


@pytest.mark.parametrize("argv, message", [
    (["explore", "--scene", "nope"], "unknown scene"),
    (["explore", "--scene-file", "/does/not/exist.bam"], "scene file not found"),
    (["explore", "--budget", "0"], "--budget"),
    (["explore", "--budget", "-3"], "--budget"),
    (["explore", "--commitment", "-1"], "--commitment"),
    (["explore", "--commitment", "nan"], "--commitment"),
    (["explore", "--distance-scale", "0"], "--distance-scale"),
    (["explore", "--distance-scale", "inf"], "--distance-scale"),
    (["explore", "--devices", "0"], "--devices"),
    (["explore", "--check-column", "-0.5"], "--check-column"),
    (["explore", "--check-column", "nan"], "--check-column"),
    (["explore", "--plan-time-limit", "0"], "--plan-time-limit"),
    (["explore", "--plan-time-limit", "nan"], "--plan-time-limit"),
    (["explore", "--max-expansions", "0"], "--max-expansions"),
    (["explore", "--budget", "inf"], "--budget"),
    (["explore", "--budget", "nan"], "--budget"),
    (["explore", "--iterations", "0"], "--iterations"),
    (["explore", "--width", "-4"], "--width"),
    (["explore", "--policy", "greedy"], "--policy"),
    (["render", "--gaussians", "0"], "--gaussians"),
    (["render", "--width", "0"], "--width"),
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    out = tmp_path / "o"
    code = cli.main(argv + ["--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not out.exists()  # nothing written, not even the folder


def test_cli_unwritable_output_and_unreadable_scene(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["explore", "--out", str(blocker / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err
    bad = tmp_path / "bad.egg"
    bad.write_text("not a model {{{")
    assert cli.main(["explore", "--scene-file", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert "scene file" in capsys.readouterr().err


def test_cli_resume_with_other_settings_fails_and_keeps_the_checkpoint(tmp_path, capsys):
    from rtguide_jax import io as rio

    ckpt = tmp_path / "run" / "checkpoint"
    meta = {"step": 3, "config": {"seed": 0, "policy": "rtguide", "uncertainty_rule": "displacement",
                                  "target_hysteresis": 0.5, "distance_scale": 4.0}}
    rio.save_checkpoint(str(ckpt), {"x": np.zeros(3)}, meta)
    before = sorted(p.name for p in ckpt.iterdir())
    for extra, message in ((["--uncertainty-rule", "per_step"], "--uncertainty-rule displacement"),
                           (["--uncertainty-rule", "displacement", "--policy", "frontier"], "--policy rtguide"),
                           (["--uncertainty-rule", "displacement", "--commitment", "0"], "--commitment 0.5"),
                           (["--uncertainty-rule", "displacement", "--distance-scale", "8"], "--distance-scale 4.0"),
                           # Made before check_column was saved: with the ball (0).
                           (["--uncertainty-rule", "displacement", "--distance-scale", "4", "--check-column", "0.7"],
                            "--check-column 0.0"),
                           # Made before the A*'s limits were saved: 1 s and 1200 expansions.
                           (["--uncertainty-rule", "displacement", "--distance-scale", "4", "--check-column", "0",
                             "--plan-time-limit", "inf"], "--plan-time-limit 1.0"),
                           (["--uncertainty-rule", "displacement", "--distance-scale", "4", "--check-column", "0",
                             "--max-expansions", "5000"], "--max-expansions 1200")):
        code = cli.main(["explore", "--resume", str(tmp_path / "run"), "--quiet"] + extra)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0]
    assert sorted(p.name for p in ckpt.iterdir()) == before
    # A checkpoint from before distance_scale was saved in it was made with the then default, 4 m:
    # resuming it with today's default (8 m) must not silently change the run.
    del meta["config"]["distance_scale"]
    old = tmp_path / "old" / "checkpoint"
    rio.save_checkpoint(str(old), {"x": np.zeros(3)}, meta)
    assert explore.ExploreConfig().guidance.distance_scale != 4.0
    code = cli.main(["explore", "--resume", str(tmp_path / "old"), "--quiet", "--uncertainty-rule", "displacement"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--distance-scale 4.0" in err[0]


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_explore_end_to_end(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    # A camera other than the default, and LPIPS off: rtguide evaluate must take the run's
    # evaluation settings (metrics.json says them).
    code = subprocess.run([sys.executable, "-m", "rtguide_jax.cli", "explore", "--scene", "box_room", "--budget", "3",
                           "--width", "64", "--height", "48", "--test-views", "6", "--lpips", "off",
                           "--plan-time-limit", "inf", "--out", str(out), "--quiet", "--rerun", str(out / "run.rrd"),
                           "--viz", "--viz-port", str(_free_port())], env=env, capture_output=True, text=True, timeout=900)
    assert code.returncode == 0, code.stderr[-2000:]
    assert "live view at http://127.0.0.1:" in code.stderr
    m = json.load(open(out / "metrics.json"))
    for key in ("psnr", "ssim", "lpips", "depth_rmse", "coverage", "collisions", "sim_time_s", "wall_time_s", "steps", "n_gaussians"):
        assert key in m
    for name in ("map.ply", "trajectory.csv", "topdown.png", "views.png", "metrics_over_time.png", "run.rrd"):
        assert (out / name).exists()
    g = rio.read_ply(str(out / "map.ply"))
    assert g.capacity == m["n_gaussians"]
    ev = subprocess.run([sys.executable, "-m", "rtguide_jax.cli", "evaluate", str(out)], env=env, capture_output=True,
                        text=True, timeout=900)
    assert ev.returncode == 0, ev.stderr[-2000:]
    ev_json = json.load(open(out / "evaluation.json"))
    assert ev_json["n_gaussians"] == m["n_gaussians"]
    assert m["evaluation_settings"]["width"] == 64 and m["evaluation_settings"]["test_views"] == 6
    assert ev_json["evaluation_settings"] == m["evaluation_settings"] and m["evaluation_settings"]["lpips"] is False
    assert np.isnan(m["lpips"]) and np.isnan(ev_json["lpips"])
    for key in ("psnr", "ssim", "depth_rmse", "coverage", "accuracy_cm"):  # the run's own figures
        assert ev_json[key] == pytest.approx(m[key], rel=1e-4, abs=1e-5), key
    assert (out / "misses.png").exists() and "missed surface samples" in ev.stdout
    assert sum(r["samples"] for r in ev_json["misses"]["by_path_distance"]) == ev_json["misses"]["samples"]


def test_evaluation_settings_of_a_metrics_file_written_before_they_were_recorded():
    """rtguide evaluate on an older run folder: the explorer's defaults, under the camera and
    evaluation settings an experiment's metrics.json lists (Table III cells: ``settings``)."""
    from rtguide_jax import report

    cfg = explore.ExploreConfig()
    default = report.saved_evaluation_settings({"scene": "room0", "seed": 0})
    assert default == {"width": cfg.camera.width, "height": cfg.camera.height, "hfov": cfg.camera.hfov,
                       "test_views": cfg.evaluation.test_views, "coverage_samples": cfg.evaluation.coverage_samples,
                       "accuracy_samples": cfg.evaluation.accuracy_samples, "lpips": True}
    cell = report.saved_evaluation_settings({"settings": {"camera.width": 80, "camera.height": 60,
                                                          "mapper.densify_stride": 1, "evaluation.test_views": 5}})
    assert cell == {**default, "width": 80, "height": 60, "test_views": 5}
    recorded = {**default, "width": 48, "hfov": 70.0, "lpips": False}
    assert report.saved_evaluation_settings({"settings": {"camera.width": 80}, "evaluation_settings": recorded}) == recorded
    assert report.saved_evaluation_settings({"settings": {"evaluation.lpips": False}})["lpips"] is False


@pytest.mark.parametrize("bad", [{"width": 0}, {"hfov": 180.0}, {"test_views": 2.5}, {"height": float("inf")},
                                 {"coverage_samples": "many"}, {"lpips": "yes"}, {"lpips": 1}])
def test_cli_evaluate_refuses_bad_evaluation_settings_in_one_line(tmp_path, capsys, bad):
    run = tmp_path / "run"
    run.mkdir()
    rio.write_ply(str(run / "map.ply"), rg.Gaussians.create(np.zeros((1, 3)), np.full(1, 0.05), np.full((1, 3), 0.5),
                                                            np.full(1, 0.5)))
    (run / "metrics.json").write_text(json.dumps({"scene": "box_room", "seed": 0, "evaluation_settings": bad}))
    code = cli.main(["evaluate", str(run)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "metrics.json" in err[0], err
    assert not (run / "evaluation.json").exists()


def test_cli_planner_limits_reach_the_search_and_make_runs_repeat(tmp_path):
    """--max-expansions bounds every A* search of the run (to within one batch), and with
    --plan-time-limit inf nothing of the path depends on the machine's speed: two runs write the
    same trajectory."""
    cfg = explore.ExploreConfig.planner
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert cli.main(["explore", "--scene", "box_room", "--budget", "4", "--out", str(out), "--quiet",
                         "--plan-time-limit", "inf", "--max-expansions", "40"]) == 0
        history = json.load(open(out / "history.json"))
        searched = [r["expansions"] for r in history if r["expansions"] is not None]
        assert searched and max(searched) < 40 + cfg.batch
        runs.append((out / "trajectory.csv").read_text())
    assert runs[0] == runs[1] and len(runs[0].splitlines()) > 3


def wall_map(path):
    """Two walls of Gaussians with a gap at y = 0.9, saved as a 3DGS PLY."""
    ys = np.arange(-2.0, 2.0, 0.05)
    wall = np.stack([np.full_like(ys, 1.5), ys, np.full_like(ys, 0.3)], 1)
    wall = wall[np.abs(wall[:, 1] - 0.9) > 0.45]
    g = rg.Gaussians.create(wall, np.full(len(wall), 0.02), np.zeros((len(wall), 3)), np.full(len(wall), 0.5))
    rio.write_ply(str(path), g)
    return g


def test_cli_plan_in_a_saved_map(tmp_path, capsys):
    from rtguide_jax.plan import collision, primitives, search

    g = wall_map(tmp_path / "map.ply")
    out = tmp_path / "plan"
    code = cli.main(["plan", "--map", str(tmp_path / "map.ply"), "--start", "0.3,0,0", "--goal", "2.6,0.9",
                     "--time-limit", "inf", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    res = json.load(open(out / "plan.json"))
    assert (out / "plan.png").exists() and res["status"] == "ok" and res["reached_goal"]
    assert res["gaussians"] == g.capacity
    # The path is the planner's own, and no dense check finds a collision along it.
    cfg = search.PlannerConfig(robot_radius=0.2, time_limit=math.inf, max_expansions=20000)
    idx = collision.CollisionIndex.build(g, cfg.robot_radius)
    ref = search.plan(np.array([0.3, 0.0, 0.0]), np.array([2.6, 0.9]), idx.check, None, cfg)
    np.testing.assert_allclose(np.asarray(res["controls"]), np.asarray(ref.chosen.controls), atol=1e-4)
    s = jnp.asarray([0.3, 0.0, 0.0], jnp.float32)
    for u in res["controls"]:
        _, samples = primitives.expand(s, jnp.asarray([u], jnp.float32), 1.0, 32)
        pts = search.sample_points(np.asarray(samples), cfg.check_heights)
        assert not bool(np.any(np.asarray(collision.check(pts, g, cfg.robot_radius))))
        s = primitives.integrate(s, jnp.asarray(u, jnp.float32), 1.0)
    # Behind a closed wall: no path, exit 1 with the status printed.
    ys = np.arange(-6, 6, 0.05)
    closed = np.stack([np.full_like(ys, 1.0), ys, np.full_like(ys, 0.3)], 1)
    rio.write_ply(str(tmp_path / "closed.ply"), rg.Gaussians.create(closed, np.full(len(ys), 0.02),
                                                                   np.zeros((len(ys), 3)), np.full(len(ys), 0.5)))
    capsys.readouterr()
    assert cli.main(["plan", "--map", str(tmp_path / "closed.ply"), "--start", "0,0,0", "--goal", "2,0",
                     "--max-expansions", "300", "--time-limit", "inf"]) == 1
    assert json.loads(capsys.readouterr().out)["reached_goal"] is False


def test_cli_plan_with_a_column_goes_around_a_table_top(tmp_path, capsys):
    """A table top at 0.75 m with nothing under it: the ball at 0.3 m drives under it, the
    column (0.3 to 1.0 m) goes around; the CLI's path equals the planner's own on a slab index."""
    from rtguide_jax.plan import collision, search

    xs, ys = np.meshgrid(np.arange(1.0, 2.0, 0.04), np.arange(-0.5, 0.5, 0.04))
    top = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.75)], 1)
    g = rg.Gaussians.create(top, np.full(len(top), 0.02), np.zeros((len(top), 3)), np.full(len(top), 0.9))
    rio.write_ply(str(tmp_path / "table.ply"), g)
    paths = {}
    for column in ("0", "0.7"):
        out = tmp_path / f"plan{column}"
        assert cli.main(["plan", "--map", str(tmp_path / "table.ply"), "--start", "0,0,0", "--goal", "3,0",
                         "--check-column", column, "--time-limit", "inf", "--out", str(out)]) == 0, capsys.readouterr().err
        paths[column] = np.asarray(json.load(open(out / "plan.json"))["states"])[:, :2]
    under = lambda xy: bool(np.any((xy[:, 0] > 1.0) & (xy[:, 0] < 2.0) & (np.abs(xy[:, 1]) < 0.5)))  # noqa: E731
    assert under(paths["0"]) and not under(paths["0.7"])
    cfg = search.PlannerConfig(robot_radius=0.2, time_limit=math.inf, max_expansions=20000, check_column=0.7)
    idx = collision.CollisionIndex.build(g, cfg.robot_radius, heights=cfg.check_heights, column=0.7)
    ref = search.plan(np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0]), idx.check, None, cfg)
    np.testing.assert_allclose(paths["0.7"], np.asarray(ref.chosen.states)[:, :2], atol=1e-4)


@pytest.mark.parametrize("extra, message", [
    (["--start", "1,2", "--goal", "2,0"], "--start"),
    (["--start", "0,0,nan", "--goal", "2,0"], "--start"),
    (["--start", "0,0,0", "--goal", "a,b"], "--goal"),
    (["--start", "0,0,0", "--goal", "2,0", "--robot-radius", "0"], "--robot-radius"),
    (["--start", "0,0,0", "--goal", "2,0", "--check-column", "-1"], "--check-column"),
])
def test_cli_plan_bad_input(extra, message, tmp_path, capsys):
    wall_map(tmp_path / "map.ply")
    assert cli.main(["plan", "--map", str(tmp_path / "map.ply")] + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert cli.main(["plan", "--map", str(tmp_path / "none.ply"), "--start", "0,0,0", "--goal", "1,1"]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    assert cli.main(["plan", "--map", str(tmp_path / "bad.ply"), "--start", "0,0,0", "--goal", "1,1"]) == 2


def test_a_contact_is_stopped_counted_and_explained():
    """Driving into a wall stops the robot before the contact, counts it, and records whether the
    planner's map knew the obstacle (it does once the wall is observed, not on an empty map)."""
    scene = sim.make_scene("box_room")  # 4 x 3 m, inner wall faces at x = 3.95
    for observed in (True, False):
        ex = explore.Explorer(scene, SMALL, seed=0, start=(3.3, 1.5, 0.0))
        if observed:
            ex.observe()
        ex.last_index = ex.planning_map().index
        v = ex.cfg.planner.v_max
        assert 3.3 + v * ex.cfg.planner.dt > 3.75  # a full-speed second reaches the wall
        assert not ex.execute(np.array([v, 0.0], np.float32))
        assert ex.collisions == 1 and len(ex.contacts) == 1
        contact = ex.contacts[0]
        assert not scene.is_free(np.array([contact["at"]]), SMALL.robot_radius)[0]
        assert scene.is_free(ex.state[None, :2], SMALL.robot_radius)[0] and ex.state[0] <= 3.75 + 1e-9
        assert contact["in_planning_map"] is observed
        # The bump is remembered: the planner's check now refuses the contact position (though the
        # unobserved map holds nothing there); on the empty map the robot's own position stays free.
        here, there = np.array([[*ex.state[:2], 0.3]]), np.array([[*contact["at"], 0.3]])
        collides = ex.planning_map().collides
        assert bool(np.asarray(collides(there))[0])
        assert bool(np.asarray(ex.planning_map().index.check(there))[0]) is observed
        assert observed or not bool(np.asarray(collides(here))[0])
        assert contact["obstacle"][0] == pytest.approx(contact["at"][0] + SMALL.planner.robot_radius, abs=1e-6)
        t = ex.sim_time
        ex.execute(np.array([v, 0.0], np.float32))  # into the wall again: time still advances
        assert ex.sim_time > t and ex.collisions == 2


def test_unknown_policy_uncertainty_rule_or_setting_fails_clearly():
    scene = sim.make_scene("box_room")
    with pytest.raises(ValueError, match="unknown policy"):
        explore.Explorer(scene, config.replace(SMALL, "policy", "greedy"))
    with pytest.raises(ValueError, match="uncertainty rule"):
        explore.Explorer(scene, config.replace(SMALL, "uncertainty.rule", "gradient"))
    with pytest.raises(ValueError, match="guidance links"):
        explore.Explorer(scene, config.replace(SMALL, "guidance.links", "rrt"))
    with pytest.raises(ValueError, match="boundary_omega 'median'"):
        explore.Explorer(scene, config.replace(SMALL, "guidance.boundary_omega", "median"))
    with pytest.raises(ValueError, match="unknown setting 'mapper.lr_mean'"):
        config.from_dict({"mapper": {"lr_mean": 1e-3}})
    ex = explore.Explorer(scene, config.replace(SMALL, "mapper.iterations", 3))
    assert ex.mapper.cfg.iterations == 3 and ex.mapper.cfg.densify_stride == SMALL.mapper.densify_stride


def test_gt_survey_records_when_its_path_is_done(tmp_path):
    """survey_done_at (the GT survey's duration, the unit of the budgets) is the simulated time at
    which the last stop of the first pass was done (reached and its yaws faced); the survey then
    begins again in the reverse order; both survive a checkpoint."""
    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, config.replace(SMALL, "policy", "gt"), seed=0)
    gt = ex.policy
    assert gt.decide(ex, None).finished is None and gt.stops and gt.survey_done_at is None and gt.passes == 1
    x, y = ex.state[:2] + 0.1
    far = (float(gt.stops[-1][0]), float(gt.stops[-1][1]))
    heading = float(ex.state[2])
    gt.plan = [(x, y, [heading - 2.0]), (far[0], far[1], [heading])]
    gt.stops = [(x, y, [heading - 2.0]), (far[0], far[1], [])]  # the first stop is reached; one yaw to face there
    ex.sim_time = 12.5
    d = gt.decide(ex, None)
    assert d.look_around and d.turn == -1 and gt.survey_done_at is None  # turns towards the yaw first, clockwise
    ex.state[2] = heading - 2.0 + 0.1
    d = gt.decide(ex, None)  # the yaw is faced: on to the far stop
    assert not d.look_around and d.goal is not None and np.allclose(gt.stops[0][:2], far)
    ex.state[:2] = far
    ex.state[2] = heading
    ex.sim_time = 30.0
    d = gt.decide(ex, None)  # the pass is done; the next pass begins at the far stop, its yaw already faced
    assert gt.survey_done_at == 30.0 and gt.passes == 2 and d.finished is None
    assert np.allclose(gt.stops[0][:2], (x, y)) and d.goal is not None
    ex.sim_time = 40.0
    gt.stops = []
    gt.decide(ex, None)
    assert gt.survey_done_at == 30.0 and gt.passes == 3  # the first completion counts
    arrays, meta = ex.state_dict()
    again = explore.Explorer(scene, config.replace(SMALL, "policy", "gt"), seed=0)
    again.load_state_dict(arrays, meta)
    assert again.policy.survey_done_at == 30.0 and again.policy.passes == 3 and again.policy.plan == gt.plan
    assert again.policy.summary() == {"survey_done_at_s": 30.0, "survey_passes": 3, "survey_views": 2}


def test_greedy_cover_and_tour_against_brute_force():
    """greedy_cover sees every sample some view sees, each pick adds a sample, and it is within the
    greedy bound H(largest set) of the smallest cover (brute force over subsets); tour visits every
    point once, no longer than the nearest-neighbour tour and no shorter than the best (brute force
    over orders)."""
    import itertools

    from rtguide_jax.policies import gt_survey

    rng = np.random.default_rng(0)
    for _ in range(20):
        seen = rng.uniform(size=(7, 12)) < 0.3
        chosen = gt_survey.greedy_cover(seen)
        assert np.array_equal(seen[chosen].any(axis=0), seen.any(axis=0))
        covered = np.zeros(12, bool)
        for k in chosen:
            assert (seen[k] & ~covered).any()
            covered |= seen[k]
        best = next(r for r in range(8) for sub in itertools.combinations(range(7), r)
                    if np.array_equal(seen[list(sub)].any(axis=0), seen.any(axis=0)))
        h = sum(1 / i for i in range(1, int(seen.sum(axis=1).max()) + 1))
        assert best <= len(chosen) <= best * h + 1e-9
        pts = rng.uniform(0, 5, (6, 2))
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        order = gt_survey.tour(dist)
        assert sorted(order) == [1, 2, 3, 4, 5]

        def length(o):
            return sum(dist[a, b] for a, b in zip([0, *o], o))
        nn, left = [0], set(range(1, 6))
        while left:
            nn.append(min(left, key=lambda j: dist[nn[-1], j]))
            left.remove(nn[-1])
        optimum = min(length(list(p)) for p in itertools.permutations(range(1, 6)))
        assert optimum - 1e-9 <= length(order) <= length(nn[1:]) + 1e-9


def test_gt_views_cover_every_observable_sample_from_the_true_free_floor():
    """GT's stops are positions of the reachable true free floor (a flood fill as reference) and its
    views, rendered anew, see every surface sample that some candidate view sees; the goal handed to
    the primitives lies on the free floor within the horizon."""
    from scipy import ndimage

    import rtguide_jax as rg
    from rtguide_jax.baselines import FREE
    from rtguide_jax.policies import gt_survey

    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, config.replace(SMALL, "policy", "gt"), seed=0)
    goal = ex.policy.decide(ex, None).goal
    stops = list(ex.policy.stops)
    grid = ex.policy.grid()
    centres = grid.origin + (np.indices(grid.shape).reshape(2, -1).T + 0.5) * grid.res
    free = scene.is_free(centres, SMALL.robot_radius + 0.05).reshape(grid.shape)
    assert np.array_equal(grid.grid == FREE, free)
    labels, _ = ndimage.label(free, structure=np.ones((3, 3)))
    home = labels[tuple(grid.cell(ex.state[:2]))]
    xy = np.array([s[:2] for s in stops])
    ij = grid.cell(xy)
    assert (labels[ij[:, 0], ij[:, 1]] == home).all() and 1 < len(stops)
    assert goal is None or (free[tuple(grid.cell(goal))]
                            and np.linalg.norm(goal - ex.state[:2]) <= SMALL.guidance.frontier_horizon + grid.res)
    # Every sample a candidate sees, a chosen view sees (each chosen view rendered again).
    pts = np.asarray(scene.surface_samples(gt_survey.SAMPLES, seed=0))
    intr = rg.Intrinsics.from_fov(gt_survey.VIEW_WIDTH, gt_survey.VIEW_HEIGHT, SMALL.camera.hfov)
    views = ex.policy.candidates(grid, grid.distances(ex.state[:2]))
    seen_any = ex.policy.visibility(views).any(axis=0)
    seen = np.zeros(len(pts), bool)
    n_views = 0
    for x, y, yaws in stops:
        for w in yaws:
            pose = rg.camera_pose(x, y, w, SMALL.camera.height_m)
            _, depth = scene.render(intr, pose)
            d = np.asarray(depth)
            pc = (pts - np.asarray(pose.t)) @ np.asarray(pose.R)
            z = np.maximum(pc[:, 2], 1e-9)
            u, v = intr.fx * pc[:, 0] / z + intr.cx, intr.fy * pc[:, 1] / z + intr.cy
            inside = (pc[:, 2] > 0.05) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
            i, j = np.clip(v.astype(int), 0, intr.height - 1), np.clip(u.astype(int), 0, intr.width - 1)
            seen |= inside & (d[i, j] > 0) & (np.abs(d[i, j] - pc[:, 2]) < 0.03 + 0.01 * pc[:, 2])
            n_views += 1
    assert seen_any.sum() > 0.5 * len(pts) and np.array_equal(seen, seen_any)
    assert n_views < len(views) / 4


def test_grid_links_reach_viewpoints_behind_a_doorway():
    """guidance_links="grid": a viewpoint the tree cannot reach (behind a wall, through a door)
    is scored by its travel distance over the seen floor grid (brute-force Dijkstra), the best
    score wins, and the guidance path runs cell to cell through passable cells to it."""

    from rtguide_jax.baselines import FREE, OCCUPIED, UNKNOWN, FrontierMap

    fm = FrontierMap((np.zeros(3), np.array([3.0, 3.0, 2.6])), resolution=0.05, robot_radius=0.2)
    fm.grid[:] = FREE
    fm.grid[30, :] = OCCUPIED  # a wall at x = 1.5 m (the grid is indexed x, y) ...
    fm.grid[30, 25:45] = FREE  # ... with a 1 m door at y = 1.25-2.25
    fm.grid[41:, :] = UNKNOWN  # and unseen space beyond x = 2.05 m, traversable as in the Gaussian map
    stub = SimpleNamespace(floor=fm, state=np.array([0.5, 0.5, 0.0]),
                           cfg=config.replace(explore.ExploreConfig(), "guidance.distance_scale", 4.0))
    vps = np.array([[2.5, 0.5, 0.0], [0.8, 0.6, 0.0], [2.5, 2.8, 0.0]])
    om = np.array([3e-4, 1e-4, 2e-4])
    tree = np.array([0.0, 1e-4 * np.exp(-0.32 / 4), 0.0])  # the tree reaches only the near one
    best, path, on_grid = RTGuide.grid_links(stub, stub.state, vps, om, 1, [(0.5, 0.5), (0.8, 0.6)], tree,
                                             fm.distances(stub.state[:2], unknown=True))
    # Passable by brute force: not occupied and farther than the robot radius from every occupied cell.
    ii, jj = np.indices(fm.shape)
    occ = np.argwhere(fm.grid == OCCUPIED)
    near = np.min(np.hypot(ii[..., None] - occ[:, 0], jj[..., None] - occ[:, 1]), -1) * fm.res
    passable = (fm.grid != OCCUPIED) & (near > 0.2)
    dist = brute_dijkstra(passable, tuple(fm.cell(stub.state[:2])), fm.res)
    ij = fm.cell(vps[:, :2])
    d = np.minimum(dist[ij[:, 0], ij[:, 1]], np.where(tree > 0, -4.0 * np.log(np.maximum(tree, 1e-300) / om), np.inf))
    want = graph.cost_benefit(om, d, scale=4.0)
    assert on_grid and best == int(np.argmax(want)) == 0
    pts = np.asarray(path)
    np.testing.assert_allclose(pts[0], stub.state[:2])
    np.testing.assert_allclose(pts[-1], vps[0, :2])
    cells = fm.cell(pts[1:-1])
    assert np.all(np.abs(np.diff(cells, axis=0)).max(1) <= 1)  # neighbouring cells
    assert passable[cells[:, 0], cells[:, 1]].all()
    assert (fm.grid[cells[:, 0], cells[:, 1]] == UNKNOWN).any()  # through unseen space
    assert np.any((pts[:, 0] > 1.45) & (pts[:, 0] < 1.6) & (pts[:, 1] > 1.25) & (pts[:, 1] < 2.25))  # the door
    arc = np.sum(np.linalg.norm(np.diff(pts[1:-1], axis=0), axis=1))
    assert arc == pytest.approx(dist[ij[0, 0], ij[0, 1]], abs=1e-6)
    # The tree's viewpoint wins where it scores best: nothing changes.
    tree2 = np.array([0.0, 1.0, 0.0])
    assert RTGuide.grid_links(stub, stub.state, vps, om, 1, ["tree"], tree2,
                              fm.distances(stub.state[:2], unknown=True)) == (1, ["tree"], False)


def test_region_viewpoints_the_robot_has_just_taken_are_no_candidates():
    """``guidance.taken_radius``: RT-GuIDE's region viewpoints are those it samples without the
    filter (same random state) less the ones within the radius and yaw of a frame's pose of the
    last ``taken_steps`` steps; a pose older than that takes nothing."""
    scene = sim.make_scene("box_room")
    cfg = config.replace(SMALL, "guidance.taken_steps", 3)
    ex = explore.Explorer(scene, cfg, seed=0, start=(1.0, 1.5, 0.0))
    for _ in range(5):
        ex.step()
    inner = ex.policy.inner
    pmap = ex.planning_map()
    state = inner.rng.bit_generator.state
    inner.cfg = config.replace(cfg, "guidance.taken_radius", 0.0)
    off = inner.candidates(ex, pmap)
    # Frames from beside three of the viewpoints, turned a little: the last two recent, the first old.
    v = off.viewpoints
    for k, step in ((0, 0), (3, ex.step_count), (7, ex.step_count - 1)):
        ex.log.append({"x": v[k, 0] + 0.3, "y": v[k, 1] - 0.2, "theta": v[k, 2] + 0.5, "step": step, "event": "test"})
    inner.rng.bit_generator.state = state
    inner.cfg = cfg
    on = inner.candidates(ex, pmap)
    gc = cfg.guidance
    poses = [(e["x"], e["y"], e["theta"]) for e in ex.log if e["step"] > ex.step_count - gc.taken_steps]
    taken = graph.views_taken(off.viewpoints, poses, radius=gc.taken_radius, yaw=math.radians(gc.taken_yaw))
    np.testing.assert_array_equal(on.viewpoints, off.viewpoints)  # the same sample, the taken ones marked
    np.testing.assert_array_equal(on.taken, taken)
    assert taken[3] and taken[7] and not taken[0] and off.taken is None
    # The choice is among the others: the one the unmarked viewpoints alone give.
    fresh = rtguide_policy.subset(on, ~taken)._replace(taken=None)
    assert inner.choose(ex, pmap, on).chosen == inner.choose(ex, pmap, fresh).chosen is not None


def test_views_just_taken_are_chosen_when_no_other_viewpoint_can_be():
    """RTGuide.choose: when none of the viewpoints not just taken is collision-free and reachable
    (here every one of them is moved out of the known space), the choice is the one among all of
    them, which is the one among the taken ones; with one usable viewpoint left it is chosen, even
    against taken ones scored a thousand times higher."""
    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, SMALL, seed=0, start=(1.0, 1.5, 0.0))
    for _ in range(4):
        ex.step()
    inner, pmap = ex.policy.inner, ex.planning_map()
    c = inner.candidates(ex, pmap)
    assert len(c.viewpoints) >= 4
    taken = np.zeros(len(c.viewpoints), bool)
    taken[::2] = True
    away = c.viewpoints.copy()
    away[~taken, :2] += 100.0  # outside the known box: no untaken viewpoint is usable
    marked = c._replace(viewpoints=away, taken=taken)
    only_taken = rtguide_policy.subset(marked, taken)._replace(taken=None)
    assert inner.choose(ex, pmap, rtguide_policy.subset(marked, ~taken)._replace(taken=None)).chosen is None
    chosen = inner.choose(ex, pmap, marked).chosen
    assert chosen is not None and chosen == inner.choose(ex, pmap, only_taken).chosen
    assert any(np.allclose(chosen[:3], v) for v in c.viewpoints[taken])
    # One untaken viewpoint back in place: it is the choice, however well the taken ones score.
    usable = [int(i) for i in np.flatnonzero(~taken)
              if inner.choose(ex, pmap, rtguide_policy.subset(c, [i])._replace(taken=None)).chosen is not None]
    assert usable
    k = usable[0]
    back = marked._replace(viewpoints=np.where(np.arange(len(away))[:, None] == k, c.viewpoints, away),
                           omega=np.where(taken, 1e3, 1.0) * c.omega)
    assert inner.choose(ex, pmap, back).chosen[:3] == tuple(float(v) for v in c.viewpoints[k])


def _commitment(**kwargs):
    """A Commitment (no inner policy needed for keep_target), a stub world and its straight-line travel."""
    wrapper = Commitment(SimpleNamespace(name="inner"), explore.CommitmentConfig(**kwargs),
                         goal_radius=explore.ExploreConfig().planner.goal_radius)
    world = SimpleNamespace(state=np.zeros(3), step_count=0)
    return wrapper, world, lambda x, y: math.hypot(x - world.state[0], y - world.state[1])


def test_target_hysteresis_keeps_the_last_target_until_reached():
    c, world, travel = _commitment(hysteresis=0.25)
    held = (3.0, 1.0, 0.5, 2, math.inf, 0)
    c.target = held
    vps, om, rid = np.array([[1.0, 1.0, 0.0]]), np.array([4.0]), np.array([0])
    omega = np.array([4.0, 0.0, 2.0])
    v2, o2, r2 = c.keep_target(world, vps, om, rid, omega, travel)
    np.testing.assert_allclose(v2[-1], [3.0, 1.0, 0.5])
    assert o2[-1] == pytest.approx(2.5) and r2[-1] == 2 and len(v2) == 2  # Omega 2 x (1 + 0.25)
    assert c.target is not None and c.target[4] == pytest.approx(math.hypot(3.0, 1.0))
    # Reached (within the goal radius) or its region emptied: dropped, the candidates unchanged.
    for state, om_k in (([3.0, 1.0 - 0.5 * c.goal_radius, 0.0], 2.0), ([0.0, 0.0, 0.0], 0.0)):
        world.state, c.target = np.array(state), held
        v3, o3, _ = c.keep_target(world, vps, om, rid, np.array([4.0, 0.0, om_k]), travel)
        assert len(v3) == 1 and c.target is None
    # Off: no wrapper (the inner policy alone), and none can be made.
    assert not isinstance(explore.Explorer(sim.make_scene("box_room"), config.replace(
        SMALL, "commitment.hysteresis", 0.0)).policy, Commitment)
    assert isinstance(explore.Explorer(sim.make_scene("box_room"), SMALL).policy, Commitment)
    with pytest.raises(ValueError, match="hysteresis"):
        _commitment(hysteresis=0.0)


def test_a_target_without_progress_is_given_up_and_its_neighbourhood_avoided():
    c, world, travel = _commitment(hysteresis=0.5, patience=3, progress=0.3, abandon_radius=1.0, abandon_steps=5)
    c.target = (4.0, 0.0, 0.0, 1, math.inf, 0)
    vps = np.array([[4.5, 0.5, 0.0], [0.0, 3.0, 0.0]])
    om, rid, omega = np.array([1.0, 1.0]), np.array([1, 0]), np.array([1.0, 1.0])
    # Progress of >= 0.3 m per step keeps the target however long it takes.
    for step in range(6):
        world.state, world.step_count = np.array([0.35 * step, 0.0, 0.0]), step
        v, _, _ = c.keep_target(world, vps, om, rid, omega, travel)
        assert len(v) == 3 and c.target[5] == 0
    # Circling at a fixed distance: given up on the third step without progress.
    for k in range(1, 4):
        world.state, world.step_count = np.array([2.0, 0.1 * k, 0.0]), 5 + k
        v, _, _ = c.keep_target(world, vps, om, rid, omega, travel)
        if k < 3:
            assert len(v) == 3 and c.target[5] == k
    assert c.target is None and c.abandoned == [(4.0, 0.0, 8 + 5)]
    # The candidate within 1 m of it is dropped until the abandonment expires, the other kept.
    np.testing.assert_allclose(v, vps[1:])
    world.step_count = 12
    assert len(c.keep_target(world, vps, om, rid, omega, travel)[0]) == 1
    world.step_count = 13
    assert len(c.keep_target(world, vps, om, rid, omega, travel)[0]) == 2 and not c.abandoned


def test_a_target_whose_searches_keep_failing_is_given_up_despite_progress():
    """failed_searches A* searches in a row that end short of the goal region (a timeout's partial
    plan) give the target up, though each step still shrinks its travel distance; a search that
    reaches the goal region starts the count again; 0 turns the rule off."""
    for limit in (3, 0):
        c, world, travel = _commitment(hysteresis=0.5, patience=10, progress=0.3, abandon_radius=1.0,
                                       abandon_steps=5, failed_searches=limit)
        c.inner.after_step = lambda w: None
        c.target = (6.0, 0.0, 0.0, 1, math.inf, 0)
        vps, om, rid, omega = np.array([[0.0, 3.0, 0.0]]), np.array([1.0]), np.array([0]), np.array([1.0, 1.0])
        statuses = ["timeout", "timeout", "ok", "timeout", "timeout", "timeout", "timeout"]
        for step, status in enumerate(statuses):
            world.state, world.step_count = np.array([0.4 * step, 0.0, 0.0]), step
            c.keep_target(world, vps, om, rid, omega, travel)
            if c.target is None:
                break
            assert c.target[5] == 0  # progress every step: the patience rule never fires
            world.last_plan = SimpleNamespace(status=status)
            c.after_step(world)
        if limit:
            # Given up at the step after the third failure in a row (the count restarted at "ok").
            assert c.target is None and step == 6 and c.abandoned == [(6.0, 0.0, 6 + 5)] and c.failed == 0
        else:
            assert c.target is not None and c.failed == 4 and not c.abandoned


def test_cli_keeps_a_persistent_compilation_cache_unless_told_not_to(tmp_path):
    """The CLI writes compiled kernels to its cache directory, and a second run reads them back
    instead of compiling; --no-compile-cache writes none."""
    def render(cache, *extra):
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "RTGUIDE_CACHE_DIR": str(cache), "JAX_LOG_COMPILES": "1"}
        run = subprocess.run([sys.executable, "-m", "rtguide_jax.cli", *extra, "render", "--gaussians", "300",
                              "--width", "32", "--height", "24", "--out", str(tmp_path / "r")],
                             env=env, capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr[-2000:]
        return run.stderr

    render(tmp_path / "cache")
    entries = os.listdir(tmp_path / "cache")
    assert entries
    second = render(tmp_path / "cache")
    assert "cache hit" in second.lower() or "persistent compilation cache hit" in second.lower()
    assert sorted(os.listdir(tmp_path / "cache")) == sorted(entries)  # nothing new to compile
    render(tmp_path / "off", "--no-compile-cache")
    assert not (tmp_path / "off").exists() or not os.listdir(tmp_path / "off")


def _checkpoint_folder(tmp_path, name, *, arrays=None, meta=None, state_text=None, arrays_bytes=None):
    run = tmp_path / name
    ckpt = run / "checkpoint"
    if arrays is not None:
        rio.save_checkpoint(str(ckpt), arrays, meta)
    else:
        ckpt.mkdir(parents=True)
    if state_text is not None:
        (ckpt / "state.json").write_text(state_text)
    if arrays_bytes is not None:
        meta_now = json.loads((ckpt / "state.json").read_text())
        (ckpt / meta_now["arrays"]).write_bytes(arrays_bytes)
    return run


def test_cli_resume_refuses_missing_corrupt_and_foreign_checkpoints(tmp_path, capsys):
    """--resume: no checkpoint, a state.json that is not JSON, a truncated or pickled arrays
    file, a checkpoint of something else, one that lacks the map: each one line, exit 2, and
    the folder left as it was."""
    ok_meta = {"step": 3, "config": {"seed": 0}}
    cases = [
        (tmp_path / "none", "no checkpoint to resume"),
        (_checkpoint_folder(tmp_path, "notjson", arrays={"x": np.zeros(3)}, meta=ok_meta, state_text="{oops"),
         "not valid JSON"),
        (_checkpoint_folder(tmp_path, "noarrays", arrays={"x": np.zeros(3)}, meta=ok_meta, state_text='{"step": 1}'),
         "names no arrays file"),
        (_checkpoint_folder(tmp_path, "truncated", arrays={"x": np.zeros(300)}, meta=ok_meta,
                            arrays_bytes=b"PK\x03\x04 truncated"), "truncated or corrupt"),
        (_checkpoint_folder(tmp_path, "pickled", arrays={"x": np.array([{"a": 1}], dtype=object)}, meta=ok_meta),
         "pickle"),
        (_checkpoint_folder(tmp_path, "foreign", arrays={"x": np.zeros(3)}, meta={"step": 3, "model": "resnet"}),
         "not a checkpoint of an exploration run"),
        (_checkpoint_folder(tmp_path, "nomap", arrays={"x": np.zeros(3)},
                            meta={"step": 3, "version": 2, "seed": 0, "config": config.to_dict(explore.ExploreConfig())}),
         "not a checkpoint of an exploration run (no sim_time"),
    ]
    for run, message in cases:
        before = sorted(str(p) for p in run.rglob("*")) if run.exists() else None
        code = cli.main(["explore", "--resume", str(run), "--quiet"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], (run.name, err)
        assert (sorted(str(p) for p in run.rglob("*")) if run.exists() else None) == before


_KILLER = """
import os, signal, sys
from rtguide_jax import cli, mapping
mode, n = sys.argv[1], int(sys.argv[2])
count = [0]
def die_on(fn):
    def wrapped(*a, **k):
        count[0] += 1
        if count[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*a, **k)
    return wrapped
if mode == "write":  # during the n-th atomic write: its temp file written, not yet renamed
    os.replace = die_on(os.replace)
else:  # while mapping the n-th frame (mid-step)
    mapping.OnlineMapper.add_frame = die_on(mapping.OnlineMapper.add_frame)
sys.exit(cli.main(sys.argv[3:]))
"""


def test_a_run_killed_at_any_moment_resumes_to_the_same_end(tmp_path):
    """SIGKILL early, mid-step and in the middle of a checkpoint write; ``--resume`` then ends
    where the uninterrupted run ends (same trajectory, same map, byte for byte)."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "RTGUIDE_CACHE_DIR": str(tmp_path / "cache")}
    flags = ["explore", "--scene", "box_room", "--budget", "5", "--plan-time-limit", "inf", "--max-expansions", "200",
             "--width", "48", "--height", "36", "--test-views", "2", "--quiet"]

    def run(*argv, kill=None):
        pre = ["-c", _KILLER, *kill] if kill else ["-m", "rtguide_jax.cli"]
        return subprocess.run([sys.executable, *pre, *argv], env=env, capture_output=True, text=True, timeout=900)

    straight = run(*flags, "--out", str(tmp_path / "straight"))
    assert straight.returncode == 0, straight.stderr[-2000:]
    want = [(tmp_path / "straight" / name).read_bytes() for name in ("trajectory.csv", "map.ply")]
    # Frame 2 is the first step's (frame 1 the start's): killed before any checkpoint is whole
    # the run has nothing to resume; later kills leave the last whole checkpoint (write 7: killed
    # mid-write with older whole checkpoints behind it, as a kill mid-step leaves them).
    for kill in (("frame", "3"), ("write", "4"), ("write", "7")):
        out = tmp_path / "_".join(kill)
        killed = run(*flags, "--out", str(out), kill=kill)
        assert killed.returncode == -9, killed.stderr[-2000:]
        assert not (out / "metrics.json").exists()
        assert not any(p.name.startswith(".tmp-") and p.stat().st_size == 0 for p in (out / "checkpoint").iterdir())
        resumed = run(*flags, "--resume", str(out))
        assert resumed.returncode == 0, (kill, resumed.stderr[-2000:])
        got = [(out / name).read_bytes() for name in ("trajectory.csv", "map.ply")]
        assert got == want, kill


def test_gt_survey_gives_up_a_stop_it_gets_no_nearer_to_though_plans_succeed_in_turn():
    """A plan that moves one segment and then fails, over and over, resets the failures in a row
    every other step; the stop is dropped once PATIENCE steps have not brought the robot PROGRESS
    nearer (in travel distance), and kept while they do; the count survives a checkpoint."""
    from rtguide_jax.policies import gt_survey

    scene = sim.make_scene("box_room")  # free along y = 1.5 from x = 0.5 to 3.5
    ex = explore.Explorer(scene, config.replace(SMALL, "policy", "gt"), seed=0)
    gt = ex.policy
    gt.decide(ex, None)
    far, other = (0.6, 1.5), (3.4, 2.4)
    ex.state[:] = (3.4, 1.5, 0.0)
    gt.stops = [(far[0], far[1], [0.0]), (other[0], other[1], [0.0])]
    gt.nearest, gt.idle = float("inf"), 0
    for k in range(gt_survey.PATIENCE + 1):  # no nearer: the robot stays; plans fail every other step
        ex.stuck = k % 2
        d = gt.decide(ex, None)
        assert np.allclose(gt.stops[0][:2], far) and d.goal is not None, k
    arrays, meta = ex.state_dict()
    again = explore.Explorer(scene, config.replace(SMALL, "policy", "gt"), seed=0)
    again.load_state_dict(arrays, meta)
    assert again.policy.idle == gt.idle == gt_survey.PATIENCE and again.policy.nearest == gt.nearest
    gt.decide(ex, None)  # one step more without progress: given up
    assert np.allclose(gt.stops[0][:2], other) and gt.idle in (0, 1)
    # Steady progress keeps a stop however many steps the way takes.
    gt.stops = [(far[0], far[1], [0.0]), (other[0], other[1], [0.0])]
    gt.nearest, gt.idle = float("inf"), 0
    ex.state[:] = (3.4, 1.5, 0.0)
    steps = 0
    while ex.state[0] > far[0] + 1.0:
        ex.stuck = steps % 2
        if steps % 3 == 0:  # 0.4 m nearer every third step
            ex.state[0] -= 0.4
        gt.decide(ex, None)
        steps += 1
    assert steps > gt_survey.PATIENCE and np.allclose(gt.stops[0][:2], far)


def test_the_executed_segment_lies_in_space_the_robot_has_seen():
    """With ``first_segment`` "seen" a primitive from the start passes only if the body at each of
    its samples lies in floor cells the depth images showed free or the body has covered: after
    one frame looking along +x, ahead passes and behind does not, and every primitive that
    passes keeps its rim inside the camera's 90-degree cone (to its depth return) or the body's
    own disc; with ``unknown`` (after a turn in place) behind passes too.  Turning in place
    always passes."""
    scene = sim.make_scene("box_room")  # 4 x 3 m
    ex = explore.Explorer(scene, SMALL, seed=0, start=(1.0, 1.5, 0.0))
    ex.observe()
    r = SMALL.robot_radius

    def states(xs, ys, th=0.0):
        return np.stack([xs, ys, np.full_like(xs, th)], -1)[None]

    ahead, behind = np.linspace(1.0, 1.6, 8), np.linspace(1.0, 0.5, 8)
    assert ex.seen_segments(states(ahead, np.full(8, 1.5)))[0]
    assert not ex.seen_segments(states(behind, np.full(8, 1.5)))[0]
    # The test of a segment after a turn in place refuses known obstacles alone: behind is unknown.
    assert ex.seen_segments(states(behind, np.full(8, 1.5)), unknown=True)[0]
    controls = np.asarray(ex.controls)
    samples = search._children(ex.state[None].astype(np.float32), controls, ex.cfg.planner)[1][0]
    ok = ex.seen_segments(samples)
    assert ok[(controls[:, 0] == 0)].all() and ok.any() and not ok.all()
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    for k in np.flatnonzero(ok):
        rim = samples[k][:, None, :2] + r * np.stack([np.cos(a), np.sin(a)], -1)[None]
        rel = rim.reshape(-1, 2) - np.array([1.0, 1.5])
        in_cone = (np.abs(rel[:, 1]) <= rel[:, 0] + 0.05) & (rel[:, 0] < 2.95)
        in_body = np.hypot(rel[:, 0], rel[:, 1]) <= r + explore.loop.SEEN_BODY_MARGIN + 0.05
        assert np.all(in_cone | in_body)
    with pytest.raises(ValueError, match="first_segment"):
        explore.Explorer(scene, config.replace(SMALL, "first_segment", "blind"))


def test_the_searchs_travel_bound_is_the_seen_floors_dijkstra_from_the_goal():
    """``heuristic_travel`` "seen": the A*'s travel bound is the Dijkstra distance from the goal
    over the cells of the seen grid not marked occupied and farther than the body's radius from
    every occupied one, within the box of the robot and the goal widened by ``heuristic_margin``
    (brute force), inf beyond; "straight": none; any other value fails."""
    scene = sim.make_scene("box_room")  # 4 x 3 m
    cfg = config.replace(SMALL, "heuristic_margin", 0.5)
    ex = explore.Explorer(scene, cfg, seed=0, start=(1.0, 1.5, 0.0))
    ex.observe()
    goal = np.array([2.6, 1.2])
    travel = ex.travel_to(goal)
    fm = ex.seen
    occ = np.argwhere(fm.grid == 2)
    cells = np.indices(fm.shape).reshape(2, -1).T
    near = np.min(np.hypot(*(cells[:, None, :] - occ[None]).transpose(2, 0, 1)), 1).reshape(fm.shape) * fm.res
    lo, hi = fm.cell(np.minimum(goal, ex.state[:2]) - 0.5), fm.cell(np.maximum(goal, ex.state[:2]) + 0.5)
    i, j = np.indices(fm.shape)
    box = (i >= lo[0]) & (i <= hi[0]) & (j >= lo[1]) & (j <= hi[1])
    ref = brute_dijkstra((fm.grid != 2) & (near > cfg.robot_radius) & box, tuple(fm.cell(goal)), fm.res)
    xy = fm.centres(cells)
    np.testing.assert_allclose(travel(xy), ref.reshape(-1))
    assert np.isfinite(travel(ex.state[None, :2]))[0] and not np.isfinite(ref[~box]).any()
    assert explore.Explorer(scene, config.replace(cfg, "heuristic_travel", "straight")).travel_to(goal) is None
    with pytest.raises(ValueError, match="heuristic_travel"):
        explore.Explorer(scene, config.replace(cfg, "heuristic_travel", "grid"))


def _wholly_solid(scene, grid_map, cells):
    """(M,) bool: which cells (M, 2) of ``grid_map`` have all four corners off the free floor (in a
    solid or outside the walls): cells no body or ray can have been in."""
    lo = grid_map.origin + np.asarray(cells, np.float64) * grid_map.res
    corners = np.concatenate([lo + grid_map.res * np.array(c) for c in ((0, 0), (1, 0), (0, 1), (1, 1))])
    free = np.asarray(scene.is_free(corners, 1e-6), bool).reshape(4, -1)
    return ~free.any(axis=0)


def test_a_bump_marks_the_unseen_solid_occupied_and_the_robot_can_still_turn():
    """Backing into the west wall of the box room, which no frame has shown: the contact stops the
    body, the unknown cells ahead of where it stopped become occupied on the seen grid, and after
    the next frame no cell within 0.5 m that lies wholly in the wall is marked free (the body's
    footprint margin would otherwise mark it).  The same backward segment no longer passes the seen test,
    not even the test after a turn in place (``unknown``); turning in place does."""
    from rtguide_jax.baselines import FREE, OCCUPIED

    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, SMALL, seed=0, start=(0.5, 1.5, 0.0))  # facing east, the wall 0.45 m behind
    ex.observe()
    back = np.array([-0.6, 0.0], np.float32)
    assert not ex.execute(back) and ex.collisions == 1
    stopped = ex.state.copy()
    assert 0.25 <= stopped[0] < 0.5
    ex.observe("recover")
    free = np.argwhere(ex.seen.grid == FREE)
    near = np.linalg.norm(ex.seen.origin + (free + 0.5) * ex.seen.res - stopped[:2], axis=1) < 0.5
    assert near.sum() > 100 and not _wholly_solid(scene, ex.seen, free[near]).any()
    occupied = np.argwhere(ex.seen.grid == OCCUPIED)
    assert _wholly_solid(scene, ex.seen, occupied).any()  # the bump's cells, behind the body

    def line(x0, x1, th=0.0):
        return np.stack([np.linspace(x0, x1, 8), np.full(8, stopped[1]), np.full(8, th)], -1)[None]

    assert not ex.seen_segments(line(stopped[0], stopped[0] - 0.3))[0]
    assert not ex.seen_segments(line(stopped[0], stopped[0] - 0.3), unknown=True)[0]  # what no turn changes
    turn = np.stack([np.full(8, stopped[0]), np.full(8, stopped[1]), np.linspace(0.0, 1.5, 8)], -1)[None]
    assert ex.seen_segments(turn)[0]


def test_an_occupied_cell_under_the_body_does_not_pin_it_and_the_rim_misses_no_cell():
    """A cell marked occupied that the body's rim crosses where it stands lets it turn in place
    and drive away, but not drive into that cell; and an unknown cell whose centre lies on the rim of a
    later sample always fails the test (the rim's points are under a cell apart), wherever on
    the rim it lies."""
    from rtguide_jax.baselines import OCCUPIED, UNKNOWN

    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, SMALL, seed=0, start=(2.0, 1.5, 0.0))
    ex.observe()
    x, y, r = 2.0, 1.5, SMALL.robot_radius
    for xy in ([x + 0.6, y], [x - 0.6, y], [x, y + 0.5], [x, y - 0.5]):
        ex.seen.mark_disc(np.array(xy), 0.6)  # the floor all around seen free
    grid = ex.seen.grid.copy()
    a = 2 * np.pi * 14 / explore.loop.FOOTPRINT_POINTS  # one of the rim's points, behind and left
    d = np.array([np.cos(a), np.sin(a)])
    p = np.array([x, y]) + r * d
    # An obstacle's cells right behind that rim point, and the cell under the point itself (a
    # return next to the body): 15 cm across.
    ii, jj = np.mgrid[0:ex.seen.shape[0], 0:ex.seen.shape[1]]
    centres = ex.seen.origin + (np.stack([ii, jj], -1) + 0.5) * ex.seen.res
    block = np.linalg.norm(centres - (p + 0.05 * d), axis=-1) < 0.09
    block &= np.linalg.norm(centres - [x, y], axis=-1) > r - 0.01
    ex.seen.grid[block] = OCCUPIED
    cell = ex.seen.cell(p)
    ex.seen.grid[cell[0], cell[1]] = OCCUPIED

    def line(step):
        return np.stack([x + np.linspace(0, 1, 8) * step[0], y + np.linspace(0, 1, 8) * step[1], np.zeros(8)], -1)[None]

    turn = np.stack([np.full(8, x), np.full(8, y), np.linspace(0.0, -1.5, 8)], -1)[None]
    assert ex.seen_segments(turn)[0] and ex.seen_segments(line(-0.4 * d))[0]
    assert not ex.seen_segments(line(0.4 * d))[0]
    rng = np.random.default_rng(0)
    end = np.array([x + 0.6, y])
    for angle in rng.uniform(0, 2 * np.pi, 200):
        ex.seen.grid = grid.copy()
        d = np.array([np.cos(angle), np.sin(angle)])
        ij = ex.seen.cell(end + r * d)
        ex.seen.grid[ij[0], ij[1]] = UNKNOWN
        last = ex.seen.origin + (ij + 0.5) * ex.seen.res - r * d  # its rim passes through the cell's centre
        samples = np.stack([np.linspace(x, last[0], 8), np.linspace(y, last[1], 8), np.zeros(8)], -1)
        assert not ex.seen_segments(samples[None])[0], angle


def test_a_robot_its_bare_footprint_holds_escapes_with_a_smaller_body(monkeypatch):
    """A Gaussian mapped 0.15 m from the robot's centre (inside its 0.2 m body, as a surface seen
    only once the robot stands beside it): the bare-footprint escape still starts in collision,
    the half body plans; with the bare footprint alone (the ladder cut to one rung) it stays stuck."""
    scene = sim.make_scene("box_room")
    ex = explore.Explorer(scene, SMALL, seed=0, start=(2.0, 1.5, 0.0))
    ex.observe()
    post = rg.Gaussians.create(np.array([[2.0, 1.65, 0.5]]), np.array([0.01]), np.full((1, 3), 0.5), np.array([0.99]))
    ex.mapper.gaussians = ex.mapper.gaussians.append(post)
    start = np.array([[2.0, 1.5, SMALL.planner.check_heights[0]]], np.float32)
    pmap = ex.planning_map()
    assert pmap.collides(start)[0] and pmap.escape().collides(start)[0]
    assert not pmap.escape(0.5 * SMALL.planner.robot_radius).collides(start)[0]
    # A goal 1.2 m ahead, whatever the policy makes of this one frame.
    monkeypatch.setattr(ex.policy, "decide", lambda world, pmap: Decision(np.array([3.2, 1.5]), []))
    res, decision = ex.plan()
    assert res.status != "start_in_collision" and res.chosen is not None
    monkeypatch.setattr(explore.loop, "ESCAPE_BODIES", (1.0,))
    stuck, _ = ex.plan()
    assert stuck.status == "start_in_collision" and stuck.chosen is None
