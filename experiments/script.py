"""How an experiment script runs: its errors as one line on stderr with exit status 2 (as `hapticjax`
does), and the device setup it does before jax starts.

Only `hapticjax` is imported from the experiments' modules; nothing in `hapticjax` imports `experiments`.
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence

EXIT_BAD_INPUT = 2


class ExperimentError(Exception):
    """Bad input or an unusable directory: printed as one line, exit status 2."""


def use_all_cpu_cores() -> None:
    """As the `hapticjax` CLI: one XLA host device per core (the table build shards over them). Call
    before jax is imported; it never overrides a user's XLA_FLAGS."""
    from hapticjax.cli import use_all_cpu_cores as use  # noqa: PLC0415 - imports no jax
    use()


def select_platform(name: str) -> None:
    """'cpu' pins jax to the CPU; 'default' leaves jax's choice (a GPU where there is one). Must run
    before jax touches a device."""
    import jax
    if name == "cpu":
        jax.config.update("jax_platforms", "cpu")


def run_main(name: str, fn: Callable[[list[str]], int], argv: Sequence[str] | None) -> int:
    """Call `fn(argv)`, turning bad input into one line on stderr and exit status 2."""
    from hapticjax.config import ConfigError
    from hapticjax.run import NonFiniteLossError, RunDirError
    from hapticjax.table import TableError
    from hapticjax.world.objects import ObjectSetError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return fn(argv)
    except (ExperimentError, ConfigError, RunDirError, TableError, ObjectSetError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NonFiniteLossError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
