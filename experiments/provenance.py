"""Where a result comes from: the command that made it, the machine (jax's devices, the CPU, versions)
and the date, recorded in every result file and run directory so numbers made on different machines
say which was where.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
from pathlib import Path
from typing import Sequence


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """The machine the numbers come from: jax's platform and devices, the CPU, core count, versions."""
    import jax
    devices = jax.devices()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return dict(platform=jax.default_backend(), device_kind=devices[0].device_kind, device_count=len(devices),
                cpu=_cpu_model(), cpu_cores=cores, arch=platform.machine(), jax=jax.__version__,
                python=platform.python_version())


def describe_machine(m: dict) -> str:
    if m["platform"] == "cpu":
        return (f"CPU ({m['cpu']}, {m['cpu_cores']} cores, {m['device_count']} XLA host device"
                f"{'s' if m['device_count'] > 1 else ''}), jax {m['jax']}")
    return (f"{m['device_count']} x {m['device_kind']} ({m['platform']}), host CPU {m['cpu']} "
            f"({m['cpu_cores']} cores), jax {m['jax']}")


def command_line(script: str, argv: Sequence[str]) -> str:
    return shlex.join(["python", f"experiments/{script}.py", *argv])


def provenance(script: str, argv: Sequence[str]) -> dict:
    return dict(command=command_line(script, argv), machine=machine(),
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
