"""Transparent huge pages for XLA:CPU's buffers: glibc's `hugetlb` tunable, set by re-executing.

XLA:CPU takes every buffer of a compiled program (activations, Winograd tiles, the transformed
kernels: tens to hundreds of MB each for the full model) from malloc, and glibc serves requests
above its mmap threshold (at most 32 MiB) with a fresh `mmap` that is unmapped again on `free`.
Under the kernel's common THP mode `madvise` such a mapping is backed by 4 KiB pages unless it is
advised `MADV_HUGEPAGE`, which glibc does only when the tunable `glibc.malloc.hugetlb=1` is set
(glibc >= 2.35). So every call faults its buffers in afresh, 4 KiB at a time, and the strided
reads of the Winograd transforms and the large matmuls miss the TLB. Tunables are read by the
dynamic loader at process start, hence `reexec_with_huge_pages` re-executes the interpreter
once with the tunable added (same argv, same PID, same file descriptors). benchmarks/README.md
("CPU huge pages") has the measured gain.

It is a CPU measure: the process re-executes only when its JAX backend will be the CPU
(`expected_backend`: `JAX_PLATFORMS` names cpu first, or no accelerator plugin is installed),
never on a TPU or GPU host. Call it only from a program's `if __name__ == "__main__":` path
(never from library code or a test process: it replaces the running process).
`O2A_HUGE_PAGES=0` turns it off.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
from collections.abc import Mapping

TUNABLE = "glibc.malloc.hugetlb"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"
OPT_OUT = "O2A_HUGE_PAGES"
MIN_GLIBC = (2, 35)
# Distributions that give JAX an accelerator backend (name prefixes, normalised to "-").
ACCELERATOR_PLUGINS = ("libtpu", "jax-cuda", "jax-rocm")


def expected_backend(environ: Mapping[str, str], installed: set[str] | None = None) -> str | None:
    """The JAX backend this process will use, told without starting JAX: the first platform
    of `JAX_PLATFORMS` when set, else "cpu" when none of ACCELERATOR_PLUGINS is among the
    `installed` distribution names (default: this interpreter's), else None (unknown)."""
    platforms = environ.get("JAX_PLATFORMS", "").strip()
    if platforms:
        return platforms.split(",")[0].strip().lower()
    if installed is None:
        installed = {
            (d.metadata["Name"] or "").lower().replace("_", "-")
            for d in importlib.metadata.distributions()
        }
    if any(name.startswith(ACCELERATOR_PLUGINS) for name in installed):
        return None
    return "cpu"


def thp_mode(path: str = THP_MODE_FILE) -> str | None:
    """The kernel's THP mode ("always", "madvise", "never"), or None where it cannot be read."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    for word in text.split():
        if word.startswith("[") and word.endswith("]"):
            return word[1:-1]
    return None


def glibc_version() -> tuple[int, int] | None:
    """(major, minor) of the C library this interpreter runs on if it is glibc, else None."""
    if not sys.platform.startswith("linux"):
        return None
    name, version = platform.libc_ver()
    if name != "glibc":
        return None
    try:
        major, minor = (int(v) for v in version.split(".")[:2])
    except ValueError:
        return None
    return major, minor


def huge_pages_environment(
    environ: Mapping[str, str],
    mode: str | None,
    libc: tuple[int, int] | None,
    backend: str | None,
) -> tuple[dict[str, str] | None, str]:
    """(environment to re-execute with, or None; why), without side effects.

    Args:
      environ: the current environment.
      mode: the kernel THP mode (`thp_mode()`).
      libc: the glibc version (`glibc_version()`), None for another C library.
      backend: the JAX backend the process will use (`expected_backend`), None if unknown;
        only "cpu" re-executes.
    """
    if environ.get(OPT_OUT, "1") == "0":
        return None, f"off ({OPT_OUT}=0)"
    if backend != "cpu":
        return None, f"not for the JAX backend {backend or 'of an installed accelerator plugin'}"
    tunables = environ.get("GLIBC_TUNABLES", "")
    if any(item.split("=", 1)[0] == TUNABLE for item in tunables.split(":") if item):
        return None, f"as set (GLIBC_TUNABLES={tunables})"
    if libc is None or libc < MIN_GLIBC:
        return None, f"not available (needs glibc >= 2.35, found {libc})"
    if mode == "always":
        return None, "kernel THP mode 'always' (every large mapping already uses huge pages)"
    if mode != "madvise":
        return None, f"not available (kernel THP mode {mode!r})"
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}=1" if tunables else f"{TUNABLE}=1"
    return env, f"re-executing with GLIBC_TUNABLES={env['GLIBC_TUNABLES']}"


def describe() -> str:
    """One line for logs: whether this process runs with the huge-page tunable, and why."""
    env, why = huge_pages_environment(
        os.environ, thp_mode(), glibc_version(), expected_backend(os.environ)
    )
    return "huge pages: " + ("off (this process was started without the tunable)" if env else why)


def reexec_with_huge_pages() -> None:
    """Re-execute this interpreter with glibc's huge-page tunable where that helps (`describe`
    says afterwards what applied). Never re-executes a program read from stdin or given with
    `-c` (it could not be run again); an exec failure raises OSError."""
    env, _ = huge_pages_environment(
        os.environ, thp_mode(), glibc_version(), expected_backend(os.environ)
    )
    if env is None or sys.argv[:1] in (["-c"], ["-"], [""]):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)
