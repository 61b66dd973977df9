"""Live view and recording run headless: a viser server on a free localhost port, a .rrd read back."""

import socket
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from rtguide_jax import explore, sim, viz
from configs import SMALL


@pytest.fixture(scope="module")
def explorer():
    ex = explore.Explorer(sim.make_scene("apartment3"), SMALL, seed=1)
    ex.run(3.0)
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
