"""Transparent huge pages for XLA:CPU's buffers: glibc's `hugetlb` tunable, set by re-executing.

XLA:CPU takes every buffer of a compiled program (activations, Winograd tiles, the transformed
kernels: tens to hundreds of MB each for the full model) from malloc, and glibc serves requests
above its mmap threshold (at most 32 MiB) with a fresh `mmap` that is unmapped again on `free`.
Under the kernel's common THP mode `madvise` such a mapping is backed by 4 KiB pages unless it is
advised `MADV_HUGEPAGE`, which glibc does only when the tunable `glibc.malloc.hugetlb=1` is set
(glibc >= 2.35). So every call faults its buffers in afresh, 4 KiB at a time, and the strided
reads of the Winograd transforms and the large matmuls miss the TLB. Tunables are read by the
dynamic loader at process start, hence `reexec_with_huge_pages` re-executes the interpreter
once with the tunable added (same argv, same PID, same file descriptors).

Measured on the project's 2-core AMD EPYC (Zen 4), jax 0.10.2, kernel THP mode `madvise`,
benchmarks/model_forward.py (`--huge-pages-ab` runs both settings interleaved), sd15 192 x 192
float32, median of 7 calls per process, on a machine whose speed drifts by ~20 % between runs
(CPU time per batch-4 call for the same work: 10.1-12.3 s):
  batch 1: with 1653-1791 ms (6 runs), without 1949-2107 ms (4 runs);
  batch 4: with 5497-6804 ms (6 runs, three of them 5497-5516), without 6372-7455 ms (4 runs);
  minor page faults per batch-4 call ~717,000 (2.8 GB in 4 KiB pages) -> ~10,000.
Keeping freed memory in the heap instead (`mmap_max=0`, a 64 GB trim threshold, one arena)
removed the faults but not the time (batch 4: 6.2-8.1 s): the gain is the huge pages.

Call it only from a program's `if __name__ == "__main__":` path (never from library code or a
test process: it replaces the running process). `O2A_HUGE_PAGES=0` turns it off.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping

TUNABLE = "glibc.malloc.hugetlb"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"
OPT_OUT = "O2A_HUGE_PAGES"
MIN_GLIBC = (2, 35)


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
    environ: Mapping[str, str], mode: str | None, libc: tuple[int, int] | None
) -> tuple[dict[str, str] | None, str]:
    """(environment to re-execute with, or None; why), without side effects.

    Args:
      environ: the current environment.
      mode: the kernel THP mode (`thp_mode()`).
      libc: the glibc version (`glibc_version()`), None for another C library.
    """
    if environ.get(OPT_OUT, "1") == "0":
        return None, f"off ({OPT_OUT}=0)"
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
    env, why = huge_pages_environment(os.environ, thp_mode(), glibc_version())
    return "huge pages: " + ("off (this process was started without the tunable)" if env else why)


def reexec_with_huge_pages() -> None:
    """Re-execute this interpreter with glibc's huge-page tunable where that helps (`describe`
    says afterwards what applied). Never re-executes a program read from stdin or given with
    `-c` (it could not be run again); an exec failure raises OSError."""
    env, _ = huge_pages_environment(os.environ, thp_mode(), glibc_version())
    if env is None or sys.argv[:1] in (["-c"], ["-"], [""]):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)
