"""Test settings: nothing is written outside temporary directories, rerun analytics stay off.

HOME and MPLCONFIGDIR point into one scratch folder for the session, removed at exit."""

import atexit
import os
import shutil
import tempfile

_scratch = tempfile.mkdtemp(prefix="jointsim-tests-")
atexit.register(shutil.rmtree, _scratch, ignore_errors=True)
os.environ.setdefault("MPLCONFIGDIR", os.path.join(_scratch, "mpl"))
os.environ["RERUN_ANALYTICS"] = "0"
os.environ["HOME"] = os.path.join(_scratch, "home")
os.makedirs(os.environ["HOME"], exist_ok=True)
