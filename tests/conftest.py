"""Test settings: nothing is written outside temporary directories, rerun analytics stay off.

HOME, MPLCONFIGDIR and Dask's temporary directory point into one scratch folder for the
session, removed at exit."""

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
# Dask's workers and scheduler keep their scratch space (dask-scratch-space) there too, not in
# the machine's temporary folder, where it would outlive the session.
os.environ["DASK_TEMPORARY_DIRECTORY"] = os.path.join(_scratch, "dask")


from jointsim.controllers.lqg import HAND_TUNED as EARLIER_LQG_WEIGHTS  # noqa: E402

# lqg's default weights before they came from `jointsim design` over four timings
# (2026-12-24): the tests whose case was built on them (a corner they miss without the motor
# fit, the detector's figures, an engine comparison near a detection threshold) keep them.
EARLIER_LQG = [f"controller.lqg.{key}={value!r}" for key, value in EARLIER_LQG_WEIGHTS.items()]
"""The same as scenario overrides."""


SHORT_TIGHTENING = {"joint.rundown_turns": 0.5, "tool.ramp_up_s": 0.02, "tool.pause_s": 0.01,
                    "tool.second_ramp_s": 0.02, "tool.final_hold_s": 0.01}
"""A short tightening as scenario keys (campaign files' [fixed])."""


def campaign_file(path, table, head, fixed, axes):
    """Write a sweep or size file: `[table]` with the `head` lines, `[fixed]` and the axes."""
    import json

    lines = [f"[{table}]", head, "[fixed]"] + [f"{k} = {json.dumps(v)}" for k, v in fixed.items()]
    for axis in axes:
        lines.append("[[axis]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in axis.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
