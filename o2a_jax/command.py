"""What every command line shares: logging, the error line and exit statuses, the entry point.

Each command module has `main(argv=None) -> int` (parses, sets up logging, runs; input it
cannot use - a missing file, a malformed dataset, checkpoint or config - is one `error: ...`
line on stderr and `EXIT_BAD_INPUT`, not a traceback) and `entry_point()` (`run_main(main)`),
the function `[project.scripts]` names. A leaf of the package (the standard library; run_main
imports o2a_jax.platforms and o2a_jax.host_memory, leaves too), so a command at any layer
imports it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from typing import NoReturn

EXIT_OK = 0
EXIT_MISMATCH = 1
"""A comparison command (o2a-compare) ran and the numbers differ beyond its tolerance."""
EXIT_BAD_INPUT = 2
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def setup_logging(level: str | int = "INFO") -> None:
    """Root logging at `level` on stderr. `force`: importing orbax installs absl's root handler
    (at WARNING), which would otherwise swallow the INFO progress lines; absl's own loggers
    (orbax's per-save lines) stay at WARNING or above."""
    logging.basicConfig(level=level, format=LOG_FORMAT, force=True)
    numeric = level if isinstance(level, int) else logging.getLevelName(level)
    logging.getLogger("absl").setLevel(max(logging.WARNING, numeric))


def bad_input(err: BaseException, label: str = "error") -> int:
    """Print `label: err` on stderr; the exit status of a run refused for its input. The
    traceback goes to the log at DEBUG (`--log-level DEBUG` where a command has it)."""
    logging.getLogger(__name__).debug("%s: %r", label, err, exc_info=err)
    print(f"{label}: {err}", file=sys.stderr)
    return EXIT_BAD_INPUT


def run_refusing_bad_input(
    run: Callable[[argparse.Namespace], int], args: argparse.Namespace
) -> int:
    """`run(args)`'s exit status after `setup_logging()`; a FileNotFoundError or ValueError
    (input it cannot use) is `bad_input`'s line and status instead."""
    setup_logging()
    try:
        return run(args)
    except (FileNotFoundError, ValueError) as err:
        return bad_input(err)


def run_main(main: Callable[[], int], *, huge_pages: bool = False) -> NoReturn:
    """Exit with `main()`'s status. `huge_pages`: first re-exec with transparent huge pages on
    the CPU backend (`host_memory.reexec_with_huge_pages`, before any XLA buffer exists), for
    the commands that run the full model. Before either, JAX's platforms are chosen so a host
    without a TPU starts no TPU runtime (`platforms.choose_quiet_platforms`)."""
    from o2a_jax.platforms import choose_quiet_platforms

    choose_quiet_platforms()
    if huge_pages:
        from o2a_jax import host_memory

        host_memory.reexec_with_huge_pages()
    sys.exit(main())
