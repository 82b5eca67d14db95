"""`mujoco.mjx`, imported quietly and on first use.

Quietly: mujoco-mjx 3.17 prints "Failed to import warp" to stdout when the optional Warp backend is
absent, which would corrupt the JSON our commands print there. On first use: importing it (with the
trimesh it pulls in) takes ~1.5 s of a ~6.5 s CLI start on the 2-core CPU, and most commands (training
or evaluating on a cached table, replay, render, every bad-input refusal) never touch MJX."""

import contextlib
import importlib
import io


class _LazyMJX:
    """Stands for the `mujoco.mjx` module: the first attribute read imports it (quietly)."""

    _module = None

    def __getattr__(self, name):
        module = type(self)._module
        if module is None:
            with contextlib.redirect_stdout(io.StringIO()):
                module = importlib.import_module("mujoco.mjx")
            type(self)._module = module
        return getattr(module, name)

    def __repr__(self):
        return "<mujoco.mjx, imported on first use>"


mjx = _LazyMJX()
