"""Under CI a skipped test fails the session (a broken optional extra must not pass silently)."""

import os
import shutil
import subprocess
import sys


def test_a_skip_fails_the_session_under_ci_only(tmp_path):
    shutil.copy(os.path.join(os.path.dirname(__file__), "conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_module_skip.py").write_text(
        "import pytest\n\npytest.importorskip('no_such_module_either')\n\ndef test_never():\n    pass\n")
    (tmp_path / "test_probe.py").write_text(
        "import pytest\n\n"
        "def test_needs_an_extra():\n    pytest.importorskip('no_such_module_anywhere')\n\n"
        "def test_plain():\n    assert True\n")
    for workers in ([], ["-n", "2"]):  # alone and under pytest-xdist, as .ci/run runs it
        results = {}
        for ci in ("true", ""):
            env = {**os.environ, "CI": ci}
            results[ci] = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *workers,
                                          str(tmp_path)], env=env, capture_output=True, text=True, timeout=300,
                                         cwd=tmp_path)
        assert results["true"].returncode == 1, results["true"].stdout[-2000:]
        out = results["true"].stdout
        assert "skipped; under CI nothing may be skipped" in out
        assert "no_such_module_anywhere" in out and "no_such_module_either" in out, out[-2000:]
        assert results[""].returncode == 0, results[""].stdout[-2000:]
