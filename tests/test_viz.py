"""Live view and recording run headless: a viser server on a free localhost port, a .rrd read back,
and the live view's page opened in headless Chromium and checked from its screenshots."""

import io
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from rtguide_jax import explore, sim, viz
from configs import SMALL


def path_length(ex):
    xy = np.array([[r["x"], r["y"]] for r in ex.log]).reshape(-1, 2)
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def explorer():
    # A tiny box_room run, stepped until the robot has driven (its first steps may turn in place),
    # so the trajectory is a line to draw.
    ex = explore.Explorer(sim.make_scene("box_room"), SMALL, seed=1)
    while path_length(ex) < 0.2 and ex.sim_time < 10.0:
        ex.step()
    assert path_length(ex) >= 0.2
    return ex


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_snapshot_holds_what_the_robot_thinks(explorer):
    s = viz.snapshot(explorer)
    n = int(np.asarray(explorer.mapper.gaussians.num_active()))
    assert s.centers.shape == (n, 3) and s.radii.shape == (n,) and s.opacities.shape == (n,)
    assert np.all((s.opacities > 0) & (s.opacities < 1)) and np.all(s.radii > 0)
    assert len(s.trajectory) == len(explorer.log)
    assert len(s.primitives) == len(s.primitive_free) == 14  # the 15 controls less standing still
    # Free/blocked colours follow the planner's own check of each primitive.
    from rtguide_jax.plan import search

    for prim, free in zip(s.primitives, s.primitive_free):
        pts = search.sample_points(np.c_[prim[:, :2], np.zeros(len(prim))][None], explorer.cfg.planner.check_heights)
        assert free == (not bool(np.any(np.asarray(explorer.last_index.check(pts)))))
    assert len(s.region_centres) == len(s.region_utility) > 0
    np.testing.assert_allclose(s.camera.t, explorer.pose().t)


def test_viser_server_serves_the_scene(explorer):
    port = free_port()
    view = viz.ViserView("127.0.0.1", port)
    try:
        assert view.port == port
        s = view.update(explorer)
        view.update(explorer)
        assert view.updates == 2 and len(s.centers) > 0
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
    finally:
        view.close()
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)


def test_rerun_recording_reads_back(explorer, tmp_path):
    import rerun as rr

    path = str(tmp_path / "run.rrd")
    rec = viz.RerunRecorder(path)
    s = rec.update(explorer)
    rec.close()
    store = rr.chunk.RrdReader(path).store()
    entities = set(store.schema().entity_paths())
    for name in ("/map/gaussians", "/robot/trajectory", "/robot/camera", "/plan/free", "/plan/blocked",
                 "/plan/candidates", "/plan/chosen", "/regions/utility"):
        assert name in entities, entities
    # The Gaussians' positions come back as logged.
    rows = 0
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == "/map/gaussians":
            batch = chunk.to_record_batch()
            col = [c for c in batch.schema.names if c.endswith("positions")][0]
            pos = np.asarray(batch.column(col).to_pylist()[0], np.float32)
            np.testing.assert_allclose(pos, s.centers, atol=1e-6)
            rows += 1
    assert rows == 1


def test_library_imports_no_viewer():
    code = "import sys, rtguide_jax, rtguide_jax.explore, rtguide_jax.cli; print('viser' in sys.modules, 'rerun' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


# ------------------------------------------------------------------ the live view in a browser
WINDOW = (1040, 520)  # wide: viser's control panel floats over the page's right 340 pixels
BROWSER_FLAGS = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-gl=angle", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--window-size={},{}".format(*WINDOW)]


@pytest.fixture(scope="module")
def chromium():
    """(chromium, chromedriver) of the system (Debian's chromium and chromium-driver), or a skip; under
    CI (CI=true, where .ci/run installs them) a missing browser fails instead.  Asked for before the
    explorer, so a skip costs no run."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        selenium = None
    if not (browser and driver and selenium):
        missing = ", ".join(n for n, ok in (("chromium", browser), ("chromedriver", driver), ("selenium", selenium)) if not ok)
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI has no {missing} (.ci/run installs Debian's chromium and chromium-driver; "
                        "selenium is in the dev extra)")
        pytest.skip(f"no {missing} (apt-get install chromium chromium-driver; pip install selenium)")
    return browser, driver


def headless_chromium(browser, driver):
    """A Selenium driver on that Chromium, the window WINDOW, WebGL on SwiftShader."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for flag in BROWSER_FLAGS:
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(driver), options=opts)
    drv.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {"width": WINDOW[0], "height": WINDOW[1],
                                                               "deviceScaleFactor": 1, "mobile": False})
    return drv


def screenshot(drv):
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(drv.get_screenshot_as_png())).convert("RGB"))


def settle(drv, ready, timeout):
    """Screenshots until one is ``ready`` and the next is the same (the page has finished drawing)."""
    end, last = time.monotonic() + timeout, None
    while True:
        im = screenshot(drv)
        if last is not None and np.array_equal(im, last) and ready(im):
            return im
        if time.monotonic() > end:
            return im
        last = im
        time.sleep(0.3)


def canvas_mask(drv, step=4):
    """(H, W) bool: where the page shows its 3D canvas, not the panel, notifications or axes over it."""
    flags = drv.execute_script(
        "const s = arguments[0], out = [];"
        "for (let y = s / 2; y < innerHeight; y += s) for (let x = s / 2; x < innerWidth; x += s) {"
        "  const e = document.elementFromPoint(x, y); out.push(e !== null && e.tagName === 'CANVAS'); }"
        "return out;", step)
    rows, cols = -(-WINDOW[1] // step), -(-WINDOW[0] // step)
    grid = np.asarray(flags, bool).reshape(rows, cols)
    return np.repeat(np.repeat(grid, step, 0), step, 1)[:WINDOW[1], :WINDOW[0]]


def near(im, rgb, tol=40):
    return np.abs(im.astype(int) - np.asarray(rgb)).max(-1) <= tol


def changed(a, b):
    return np.abs(a.astype(int) - b.astype(int)).max(-1) > 30


def test_live_view_page_draws_splats_trajectory_and_frustum(chromium, explorer, tmp_path, monkeypatch):
    """The page --viz serves, rendered by Chromium (WebGL on SwiftShader): each of the splats, the
    trajectory and the frustum is in the screenshot, in its colour, and leaves it when removed."""
    from PIL import Image
    from scipy.spatial import cKDTree

    monkeypatch.setenv("SE_OFFLINE", "true")  # Selenium Manager downloads nothing: both paths are given
    port = free_port()
    view = viz.ViserView("127.0.0.1", port)
    drv = None
    try:
        s = view.update(explorer)
        # The browser's camera: from the map's middle, above the robot, at what it did (its trajectory,
        # the frustum's apex and a bit of the frustum).
        look_at = np.r_[s.trajectory, s.camera.t[None] + 0.3 * np.asarray(s.camera.R)[:, 2][None]].mean(0)
        away = 0.5 * (s.centers.min(0) + s.centers.max(0))[:2] - look_at[:2]
        away = away / np.linalg.norm(away)
        elevation, distance = np.deg2rad(35.0), 1.7
        cam = view.server.initial_camera
        cam.look_at = tuple(look_at)
        cam.position = tuple(look_at + distance * np.r_[np.cos(elevation) * away, np.sin(elevation)])
        cam.fov = float(np.deg2rad(50.0))
        drv = headless_chromium(*chromium)
        drv.get(f"http://127.0.0.1:{port}/")

        def save(name, im):
            Image.fromarray(im).save(tmp_path / f"{name}.png")
            return im

        def without(names, before):
            for name in names:
                view.server.scene.remove_by_name(name)
            return settle(drv, lambda im: not np.array_equal(im, before), timeout=30)

        # The whole page as served, once it has drawn (the frustum's colour is on it).
        full = save("live_view", settle(drv, lambda im: near(im, viz.FRUSTUM_RGB).sum() > 100, timeout=60))
        canvas = canvas_mask(drv)
        assert full.shape[:2] == canvas.shape and canvas.mean() > 0.5, (full.shape, canvas.mean())
        assert (near(full, viz.FRUSTUM_RGB) & canvas).sum() > 1000, "the page shows no frustum"
        # The plan's chosen path starts with the segment just driven and covers it: set the plan and
        # regions aside, then take the three things away one by one.
        base = save("live_view_no_plan", without(["/plan/free", "/plan/blocked", "/plan/candidates", "/plan/chosen",
                                                  "/regions/utility"], full))
        no_traj = save("live_view_no_trajectory", without(["/robot/trajectory"], base))
        no_cam = save("live_view_no_frustum", without(["/robot/camera"], no_traj))
        no_map = save("live_view_no_splats", without(["/map/gaussians"], no_cam))
    finally:
        if drv is not None:
            drv.quit()
        view.close()

    traj = changed(base, no_traj) & canvas
    assert (traj & near(base, viz.TRAJECTORY_RGB, 25)).sum() > 100, f"trajectory: {traj.sum()} pixels changed"
    frustum = changed(no_traj, no_cam) & canvas
    assert (frustum & near(no_traj, viz.FRUSTUM_RGB)).sum() > 1000, f"frustum: {frustum.sum()} pixels changed"
    # The splats: a good part of the canvas, in the Gaussians' colours, and background once removed.
    splats = changed(no_cam, no_map) & canvas
    assert splats.sum() > 0.2 * canvas.sum(), f"splats cover {splats.sum() / canvas.sum():.1%} of the canvas"
    dist, _ = cKDTree(s.colors * 255.0).query(no_cam[splats].astype(float), p=np.inf)
    assert np.mean(dist <= 15) > 0.8, "the splats are not in the Gaussians' colours"
    assert np.mean(near(no_map[splats], (255, 255, 255), 10)) > 0.9, "removed splats leave something behind"
    # The frustum's colour was the frustum's alone.
    assert (near(no_map, viz.FRUSTUM_RGB) & canvas).sum() == 0
