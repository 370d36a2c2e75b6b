"""Test settings: nothing is written outside temporary directories, rerun analytics stay off."""

import os
import tempfile

_scratch = tempfile.mkdtemp(prefix="jointsim-tests-")
os.environ.setdefault("MPLCONFIGDIR", os.path.join(_scratch, "mpl"))
os.environ["RERUN_ANALYTICS"] = "0"
os.environ["HOME"] = os.environ.get("JOINTSIM_TEST_HOME", os.path.join(_scratch, "home"))
os.makedirs(os.environ["HOME"], exist_ok=True)
