"""Session set-up shared by every test file.

The lockstep chains of the mock and PX4 runs claim CPUs (bridge.cpu_affinity) in a lock directory
shared by every quadlink run of the user; the tests get one of their own, so that a run elsewhere on
the machine cannot hold the CPUs a test expects to claim.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

if "QUADLINK_CPU_LOCK_DIR" not in os.environ:
    _locks = tempfile.mkdtemp(prefix="quadlink-test-cpus-")
    os.environ["QUADLINK_CPU_LOCK_DIR"] = _locks  # inherited by every run the tests start
    atexit.register(shutil.rmtree, _locks, True)
