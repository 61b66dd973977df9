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
