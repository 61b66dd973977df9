import os
import sys

# The sharded kernels are tested on 4 fake CPU devices.  The flag must be set before JAX
# creates its CPU client (at the first array, not at import), so it is set here, before any
# test module runs; single-device code keeps running on device 0.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()

# The NumPy references live beside the tests.
sys.path.insert(0, os.path.dirname(__file__))

# The CLI keeps JAX's persistent compilation cache; tests that call it use a cache of their own.
if "RTGUIDE_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["RTGUIDE_CACHE_DIR"] = tempfile.mkdtemp(prefix="rtguide_test_cache_")


# Under CI (CI=true) every optional extra is installed (.ci/run), so a test skipped for a missing
# dependency means a broken install: the pytest run fails instead of passing with fewer tests.
_skipped: list = []


def _note_skip(report):
    if report.skipped and os.environ.get("CI") == "true":
        reason = report.longrepr[-1] if isinstance(report.longrepr, tuple) else report.longrepr
        _skipped.append(f"{report.nodeid}: {reason}")


def pytest_runtest_logreport(report):
    _note_skip(report)


def pytest_collectreport(report):  # a module skipped whole (pytest.importorskip at its top)
    _note_skip(report)


def pytest_sessionfinish(session, exitstatus):
    if _skipped and os.environ.get("CI") == "true" and exitstatus == 0:
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter):
    if _skipped and os.environ.get("CI") == "true":
        terminalreporter.write_line(f"CI: {len(_skipped)} test(s) skipped; under CI nothing may be skipped:", red=True)
        for line in _skipped:
            terminalreporter.write_line(f"  {line}", red=True)
