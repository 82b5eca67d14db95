"""`mujoco.mjx`, imported quietly: mujoco-mjx 3.17 prints "Failed to import warp" to stdout when the
optional Warp backend is absent, which would corrupt the JSON our commands print there."""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
