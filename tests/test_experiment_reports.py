"""experiments/closed_loop.py run as a script: its pooled Table III and the targets under it
(``--report-only`` on result JSONs written here), and one short run's checkpoint, resume and
saved map.  The scripts are run, not imported: tests and experiments do not import each other."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CLOSED_LOOP = ROOT / "experiments" / "closed_loop.py"
PREFIX = "table3_closed_loop"  # closed_loop.py writes PREFIX{--tag}.json / .md / .png
TIMEOUT_S = 600


def _env():
    """This checkout's package first, whatever the virtual environment has installed."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def _command(out, *args):
    return [sys.executable, str(CLOSED_LOOP), "--out", str(out), *args]


def _closed_loop(out, *args, ok=True):
    proc = subprocess.run(_command(out, *args), capture_output=True, text=True, env=_env(), cwd=ROOT,
                          timeout=TIMEOUT_S)
    if ok:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def _row(scene, method, psnr, coverage=0.95, collisions=0, s=1.5, finished=True):
    r = dict(scene=scene, method=method, psnr=psnr, ssim=0.8, lpips=0.2, depth_rmse=0.1, coverage=coverage,
             collisions=collisions, compute_per_step_s=s)
    if finished:  # the driver counts a row with the planner's time as a finished run
        r["plan_per_step_s"] = 0.1
    return r


def _write(out, tag, rows, budget=300.0, seed=0):
    (out / f"{PREFIX}{tag}.json").write_text(json.dumps({"settings": {"budget": budget, "seed": seed}, "rows": rows}))


def _report(out, tag):
    return json.loads((out / f"{PREFIX}{tag}.json").read_text()), (out / f"{PREFIX}{tag}.md").read_text()


def _table_line(md, scene, method):
    return next(line for line in md.splitlines() if line.startswith(f"| {scene} | {method} |"))


def test_report_pools_the_first_finished_row_of_each_scene_and_method(tmp_path):
    _write(tmp_path, "_a", [_row("room0", "frontier", 20.0), _row("room1", "frontier", 19.0, finished=False)])
    _write(tmp_path, "_b", [_row("room0", "frontier", 99.0), _row("room0", "gt", 22.0),
                            _row("room1", "fisherrf", 21.0)])  # fisherrf is not in --methods
    _write(tmp_path, "_pooled", [_row("room2", "frontier", 18.0), _row("room3", "frontier", 17.0, finished=False)])
    _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_pooled", "--merge", "_a", "_b",
                 "--methods", "frontier", "gt")
    out, md = _report(tmp_path, "_pooled")
    # Its own finished rows first, then each merged JSON's in --merge order; the first row of a
    # (scene, method) wins; unfinished rows and methods not asked for stay out.
    assert [(r["scene"], r["method"], r["psnr"], r.get("from")) for r in out["rows"]] == [
        ("room2", "frontier", 18.0, None), ("room0", "frontier", 20.0, "_a"), ("room0", "gt", 22.0, "_b")]
    assert out["settings"]["merge"] == ["_a", "_b"] and "machine" in out
    # The table names each row's JSON and averages each method over its scenes.
    assert "| from |" in md.splitlines()[2]
    assert _table_line(md, "room0", "frontier").startswith("| room0 | frontier | 20.000 | 0.800 |")
    assert _table_line(md, "room0", "frontier").endswith(" _a |")
    assert _table_line(md, "room0", "gt").endswith(" _b |")
    assert _table_line(md, "room2", "frontier").endswith(" _pooled |")
    assert "| **mean (2)** | **frontier** | 19.000 |" in md and "| **mean (1)** | **gt** | 22.000 |" in md
    assert "room1" not in md and "room3" not in md
    assert (tmp_path / f"{PREFIX}_pooled.png").stat().st_size > 0
    # A JSON made with another budget or seed is refused, naming the tag and the setting.
    _write(tmp_path, "_c", [_row("room0", "fisherrf", 21.0)], budget=150.0)
    _write(tmp_path, "_d", [_row("room0", "fisherrf", 21.0)], seed=1)
    for tag, key in (("_c", "budget"), ("_d", "seed")):
        proc = _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_refused", "--merge", tag,
                            "--methods", "frontier", ok=False)
        assert proc.returncode != 0 and f"--merge {tag}: its settings differ in {key}" in proc.stderr


def test_report_checks_the_targets_per_scene(tmp_path):
    rows = [_row("room0", "rtguide", 25.0, coverage=0.91, s=2.5),
            _row("room0", "frontier", 24.5), _row("room0", "fisherrf", 23.0),
            _row("room1", "rtguide", 30.0, coverage=0.89, collisions=1, s=1.0),
            _row("room1", "fisherrf", 20.0),
            _row("room2", "rtguide", 28.0), _row("room2", "gt", 27.0)]
    methods = ["--methods", "rtguide", "frontier", "fisherrf", "gt"]
    _write(tmp_path, "_t", rows)
    _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_t", *methods)
    out, md = _report(tmp_path, "_t")
    t = out["targets"]
    assert t["primary"] == "rtguide"  # the first method of an RT-GuIDE policy
    room0, room1, room2 = (t["scenes"][k] for k in ("room0", "room1", "room2"))
    assert room0["psnr_margin"] == pytest.approx(0.5) and room0["baselines"] == ["fisherrf", "frontier"]
    assert room0["met"] == dict(psnr=False, coverage=True, collisions=True, s_per_step=False)
    assert room1["psnr_margin"] == pytest.approx(10.0) and room1["baselines"] == ["fisherrf"]
    assert room1["met"] == dict(psnr=True, coverage=False, collisions=False, s_per_step=True)
    assert room2["psnr_margin"] is None and room2["met"]["psnr"] is None  # GT is no explorer
    assert "Targets for rtguide" in md and "- room2: PSNR no baseline rows;" in md
    assert "PSNR >= 0.8 dB above Frontier and FisherRF: met on 1 of 2 scenes" in md
    assert "coverage >= 0.9: met on 2 of 3 scenes" in md and "no collision: met on 2 of 3 scenes" in md
    assert "<= 2 s per step: met on 2 of 3 scenes" in md
    # Another RT-GuIDE method is no baseline, nor is a method the script no longer lists; --primary
    # checks the targets for another method than the first.
    _write(tmp_path, "_others", rows + [_row("room2", "rtguide_paper", 27.5), _row("room2", "frontier_old", 27.9)])
    _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_others", *methods)
    out, md = _report(tmp_path, "_others")
    assert out["targets"]["primary"] == "rtguide" and out["targets"]["scenes"]["room2"]["psnr_margin"] is None
    assert _table_line(md, "room2", "frontier_old").startswith("| room2 | frontier_old | 27.900 |")
    _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_others", *methods, "--primary", "rtguide_paper")
    t = _report(tmp_path, "_others")[0]["targets"]
    assert t["primary"] == "rtguide_paper" and list(t["scenes"]) == ["room2"]
    assert t["scenes"]["room2"]["baselines"] == [] and t["scenes"]["room2"]["coverage"] == pytest.approx(0.95)
    # No RT-GuIDE row: no targets.
    _write(tmp_path, "_gt", [r for r in rows if r["method"] == "gt"])
    _closed_loop(tmp_path, "--report-only", "--budget", "300", "--tag", "_gt", *methods)
    out, md = _report(tmp_path, "_gt")
    assert out["targets"] is None and "Targets for" not in md


def _start(out, log, *args):
    with open(log, "w") as err:  # the child keeps its own copy of the handle
        return subprocess.Popen(_command(out, *args), stdout=subprocess.PIPE, stderr=err, text=True, env=_env(),
                                cwd=ROOT)


def _wait_until(ready, proc, log):
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            raise AssertionError(f"closed_loop.py ended (rc {proc.returncode}) first: {Path(log).read_text()[-2000:]}")
        if time.monotonic() - t0 > TIMEOUT_S:
            proc.kill()
            raise AssertionError("closed_loop.py took too long")
        time.sleep(0.1)


def test_a_run_resumes_from_its_checkpoint_and_leaves_a_map_that_evaluate_reproduces(tmp_path):
    run = ["--scenes", "box_room", "--methods", "frontier", "--budget", "3", "--checkpoint-every", "1",
           "--tag", "_run"]
    folder = tmp_path / "closed_loop_runs" / "box_room_frontier"
    state = folder / "checkpoint" / "state.json"
    # Killed once it has checkpointed a step.
    killed = _start(tmp_path, tmp_path / "killed.log", *run)
    _wait_until(state.exists, killed, tmp_path / "killed.log")
    killed.kill()
    killed.wait()
    step = json.loads(state.read_text())["step"]
    assert step >= 1
    # Another seed is another run: it does not take the checkpoint (killed before it writes its
    # own first one, it leaves it as it was).
    other = _start(tmp_path, tmp_path / "other.log", *run, "--seed", "1")
    lines = iter(other.stdout.readline, "")
    said = next((line for line in lines if "box_room frontier seed 1:" in line), "")
    other.kill()
    other.wait()
    assert "made with other settings or code; starting afresh" in said
    assert json.loads(state.read_text())["step"] == step
    # The same command again goes on from the checkpoint and removes it when done.
    done = _closed_loop(tmp_path, *run)
    assert f"box_room frontier seed 0: resumed at step {step}" in done.stdout
    assert not state.parent.exists()
    (row,) = json.loads((tmp_path / f"{PREFIX}_run.json").read_text())["rows"]
    assert row["resumed"] and (row["scene"], row["method"]) == ("box_room", "frontier")
    assert row["sim_time_s"] >= 3.0 and row["steps"] > step and row["collisions"] == 0
    # The run's folder: its row (with the scene and seed rtguide evaluate needs), path, plot and map.
    saved = json.loads((folder / "metrics.json").read_text())
    assert (saved["scene"], saved["seed"], saved["psnr"], saved["steps"]) == ("box_room", 0, row["psnr"], row["steps"])
    traj = np.loadtxt(folder / "trajectory.csv", delimiter=",", skiprows=1, usecols=(0, 1, 2))
    assert len(traj) >= row["steps"] and np.all(np.isfinite(traj)) and np.all(np.diff(traj[:, 0]) >= 0)
    assert (folder / "topdown.png").stat().st_size > 0
    # The saved map, evaluated afresh by the CLI on the same test poses, gives the row's figures.
    ev = subprocess.run([sys.executable, "-m", "rtguide_jax.cli", "evaluate", str(folder)], capture_output=True,
                        text=True, env=_env(), cwd=ROOT, timeout=TIMEOUT_S)
    assert ev.returncode == 0, ev.stdout + ev.stderr
    again = json.loads((folder / "evaluation.json").read_text())
    for key in ("psnr", "ssim", "depth_rmse", "coverage", "n_gaussians"):
        assert again[key] == pytest.approx(row[key], rel=1e-3, abs=1e-3), key


TABLE3 = ROOT / "experiments" / "table3.py"


def _table3(out, *args):
    proc = subprocess.run([sys.executable, str(TABLE3), "--out", str(out), *args], capture_output=True, text=True,
                          env=_env(), cwd=ROOT, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_table3_writes_the_same_json_from_local_workers_and_from_ray(tmp_path):
    """Two runs of the table command on a tiny grid, one in this process's worker and one as tasks
    of a local Ray instance, write the same JSON (nothing in it follows wall time); a third run
    finds every cell finished and runs nothing; the paired difference is that of the rows."""
    pytest.importorskip("ray")
    grid = ["--scenes", "box_room:2", "--methods", "rtguide", "frontier", "--seeds", "0",
            "--compile-cache", str(tmp_path / "cache"), "--set", "camera.width=48", "camera.height=36",
            "evaluation.test_views=3", "evaluation.coverage_samples=2000", "evaluation.accuracy_samples=50000",
            "planner.max_expansions=300", "--coverage-every", "1"]
    _table3(tmp_path / "local", *grid, "--workers", "1")
    _table3(tmp_path / "ray", *grid, "--ray", "local", "--workers", "1")
    local = (tmp_path / "local" / "table3_closed_loop.json").read_text()
    assert local == (tmp_path / "ray" / "table3_closed_loop.json").read_text()
    again = _table3(tmp_path / "local", *grid)
    assert "0 of 2 cells to run" in again.stdout
    assert (tmp_path / "local" / "table3_closed_loop.json").read_text() == local
    table = json.loads(local)
    assert not table["missing"] and len(table["rows"]) == 2 and "wall_time_s" not in table["rows"][0]
    assert all(r["rooms"] == r["rooms_visited"] == 1 for r in table["rows"])  # box_room is one room
    rows = {(r["method"], r["seed"]): r for r in table["rows"]}
    for r in table["rows"]:  # the coverage after every step, with its simulated time
        over = np.asarray(r["coverage_over_time"])
        assert over.shape == (r["steps"], 2) and np.all(np.diff(over[:, 0]) >= 0) and over[-1, 0] == r["sim_time_s"]
        assert np.all((over[:, 1] >= 0) & (over[:, 1] <= 1))
    pair = table["paired"]["frontier"]["all"]["psnr"]
    assert pair["n"] == 1 and pair["mean"] == pytest.approx(rows[("rtguide", 0)]["psnr"] - rows[("frontier", 0)]["psnr"])
    assert np.isnan(pair["se"])  # one pair: no standard error
    assert (tmp_path / "local" / "table3_closed_loop.png").stat().st_size > 10_000
    assert "| box_room | rtguide | 1 |" in (tmp_path / "local" / "table3_closed_loop.md").read_text()


def test_table3_takes_the_grids_settings_under_those_given(tmp_path):
    """The grid "large" runs at 80 x 60 and densify stride 1 unless ``--set`` says otherwise, and
    its table records the settings its cells ran with."""
    _table3(tmp_path, "--grid", "large", "--scenes", "box_room:1", "--report-only", "--set", "camera.width=48")
    grid = json.loads((tmp_path / "table3_closed_loop.json").read_text())["grid"]
    assert grid["settings"] == {"camera.height": 60, "camera.width": 48, "mapper.densify_stride": 1}


def test_heuristic_validation_cut_off_resumes_to_the_uninterrupted_run(tmp_path):
    """A view-selection run of heuristic_validation.py cut off after its first step goes on from
    its partial file (the map rebuilt from the views taken) and ends with the rows, path, scores
    and proxy statistics of a run never cut off; the partial file is gone once it finishes."""
    script = ROOT / "experiments" / "heuristic_validation.py"
    env = dict(_env(), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))
    base = ["--scenes", "box_room", "--seeds", "0", "--steps", "2", "--iterations", "2", "--width", "32",
            "--height", "24", "--info-width", "16", "--info-height", "12", "--timing-scenes", "none", "--scatter-every", "1"]

    def run(out, *extra):
        proc = subprocess.run([sys.executable, str(script), *base, "--out", str(out), *extra], capture_output=True,
                              text=True, env=env, cwd=ROOT, timeout=TIMEOUT_S)
        assert proc.returncode == 0, proc.stdout + proc.stderr

    run(tmp_path / "whole")
    run(tmp_path / "cut", "--stop-after", "1")
    partial = tmp_path / "cut" / "heuristic_validation_partial" / "box_room_seed0.json"
    assert json.loads(partial.read_text())["path"] and not (tmp_path / "cut" / "heuristic_validation_runs" /
                                                            "box_room_seed0.json").exists()
    run(tmp_path / "cut")
    assert not partial.exists()
    a, b = (json.loads((tmp_path / d / "heuristic_validation_runs" / "box_room_seed0.json").read_text())
            for d in ("whole", "cut"))
    strip = lambda r: [{k: v for k, v in s.items() if k != "all_links_s"} for s in r["steps"]]  # noqa: E731
    assert len(a["steps"]) == 2 and strip(a) == strip(b)
    assert a["path"] == b["path"] and a["scatter"] == b["scatter"] and a["proxy"] == b["proxy"]


def _commit_field(repo: Path) -> str:
    code = "import common; print(common.provenance('', 'step_trace.py')['commit'])"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=repo / "experiments", env=dict(_env(), PYTHONPATH=str(repo)))
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1]


def test_provenance_marks_a_changed_package_dirty_from_any_working_directory(tmp_path):
    """The results' commit field: the clone's HEAD, '+dirty' once a package file differs from it
    (asked from experiments/, where the scripts run)."""
    repo = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{ROOT}", str(repo)], check=True, timeout=300)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True,
                          check=True).stdout.strip()
    assert _commit_field(repo) == head
    with open(repo / "rtguide_jax" / "plan" / "search.py", "a") as f:
        f.write("\n# a change\n")
    assert _commit_field(repo) == head + "+dirty"



def test_doorway_clearance_measures_the_generators_doorway_within_the_ground_truth(tmp_path):
    """experiments/doorway_clearance.py on one frame from 1 m: the door it measures is the gap
    make_warehouse cut in the front wall, the width the planning map leaves free for the
    robot's centre is no wider than the ground truth's (door minus the robot's diameter), and the
    A* gets through."""
    from rtguide_jax.sim import procedural

    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "doorway_clearance.py"), "--distances", "1",
                           "--sizes", "80x60:1", "--frames", "1", "--far-near", "0", "0", "--oblique", "0", "0", "--starts", "1",
                           "--out", str(tmp_path)],
                          capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads((tmp_path / "doorway_clearance_warehouse0.json").read_text())
    (run,) = out["runs"]
    x0, x1 = run["door"]
    g = procedural.make_warehouse(0)
    lo, hi = np.asarray(g.box_lo), np.asarray(g.box_hi)
    wall = (lo[:, 1] < 24.0) & (hi[:, 1] > 24.0) & (hi[:, 1] - lo[:, 1] < 0.5)
    assert x0 == pytest.approx(hi[wall & (hi[:, 0] <= x0 + 0.01), 0].max(), abs=0.01)
    assert x1 == pytest.approx(lo[wall & (lo[:, 0] >= x1 - 0.01), 0].min(), abs=0.01)
    (frame,) = run["frames"]
    assert run["densify_stride"] == 1 and frame["edge_gaussians"] > 0
    assert 0.0 <= frame["free_lane_m"] <= frame["free_on_wall_line_m"] <= x1 - x0 - 2 * out["robot_radius"] + 0.03
    # The A* from straight in front goes through the real door with either lattice, and through
    # the map's, which is open from 1 m at stride 1 (0.6 m of lane).
    assert frame["free_lane_m"] > 0.3
    for which in ("explorer/ground_truth", "fine/ground_truth", "explorer/map", "fine/map"):
        (search,) = run["passage"][which]
        assert search["status"] == "ok" and search["crossed"], (which, search)
    assert (tmp_path / "doorway_clearance_warehouse0.png").stat().st_size > 0
