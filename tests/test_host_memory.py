"""host_memory: when the process re-executes with glibc's huge-page tunable, and what it gives."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from o2a_jax import host_memory

MADVISE = "always [madvise] never\n"


def _env(environ, mode="madvise", libc=(2, 36), backend="cpu"):
    return host_memory.huge_pages_environment(environ, mode, libc, backend)


def test_adds_the_tunable_under_thp_madvise_and_keeps_other_tunables():
    env, why = _env({"PATH": "/bin"})
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert "re-executing" in why
    env, _ = _env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"})
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"


@pytest.mark.parametrize(
    ("environ", "mode", "libc", "reason"),
    [
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, "madvise", (2, 36), "as set"),
        ({"GLIBC_TUNABLES": "a.b=1:glibc.malloc.hugetlb=0"}, "madvise", (2, 36), "as set"),
        ({"O2A_HUGE_PAGES": "0"}, "madvise", (2, 36), "O2A_HUGE_PAGES=0"),
        ({}, "always", (2, 36), "'always'"),
        ({}, "never", (2, 36), "'never'"),
        ({}, None, (2, 36), "None"),
        ({}, "madvise", (2, 34), "glibc >= 2.35"),
        ({}, "madvise", None, "glibc >= 2.35"),
    ],
)
def test_no_reexecution_when_set_disabled_or_unavailable(environ, mode, libc, reason):
    env, why = _env(environ, mode, libc)
    assert env is None
    assert reason in why


def test_thp_mode_reads_the_bracketed_word(tmp_path):
    path = tmp_path / "enabled"
    path.write_text(MADVISE)
    assert host_memory.thp_mode(str(path)) == "madvise"
    path.write_text("[always] madvise never\n")
    assert host_memory.thp_mode(str(path)) == "always"
    assert host_memory.thp_mode(str(tmp_path / "missing")) is None


_CHILD = textwrap.dedent(
    """
    import ctypes, os, sys
    with open(sys.argv[1], "a") as f:
        f.write("start\\n")
    from o2a_jax import host_memory
    host_memory.reexec_with_huge_pages()

    def anon_huge_kib():
        with open("/proc/self/smaps_rollup") as f:
            for line in f:
                if line.startswith("AnonHugePages:"):
                    return int(line.split()[1])
        return 0

    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    before = anon_huge_kib()
    size = 96 << 20  # above glibc's largest mmap threshold: a fresh mapping
    ptr = libc.malloc(ctypes.c_size_t(size))
    ctypes.memset(ptr, 1, size)
    print("argv", sys.argv[1:])
    print("tunables", os.environ.get("GLIBC_TUNABLES", ""))
    print("huge_kib", anon_huge_kib() - before)
    """
)


def _run_child(tmp_path, extra_env):
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    starts = tmp_path / "starts.txt"
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "O2A_HUGE_PAGES")}
    env.update(extra_env)
    out = subprocess.run(
        [sys.executable, str(script), str(starts), "--flag", "a b"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    fields = dict(line.split(" ", 1) for line in out.strip().splitlines())
    return fields, starts.read_text().count("start")


@pytest.mark.skipif(
    not os.path.exists("/proc/self/smaps_rollup"), reason="needs Linux /proc/self/smaps_rollup"
)
def test_reexecutes_once_with_argv_and_the_mapping_gets_huge_pages(tmp_path):
    env, _ = host_memory.huge_pages_environment(
        {}, host_memory.thp_mode(), host_memory.glibc_version(), "cpu"
    )
    fields, starts = _run_child(tmp_path, {})
    assert fields["argv"] == repr([str(tmp_path / "starts.txt"), "--flag", "a b"])  # kept
    if env is None:  # this machine has no THP madvise mode or no glibc >= 2.35: nothing to do
        assert starts == 1 and fields["tunables"] == ""
        return
    assert starts == 2  # the original process and one re-execution, no loop
    assert fields["tunables"] == "glibc.malloc.hugetlb=1"
    # 96 MiB touched: with the tunable glibc advises the mapping, so it is mostly 2 MiB pages.
    assert int(fields["huge_kib"]) >= 64 << 10

    (tmp_path / "off").mkdir()
    off, starts_off = _run_child(tmp_path / "off", {"O2A_HUGE_PAGES": "0"})
    assert starts_off == 1 and off["tunables"] == ""
    assert int(off["huge_kib"]) < 16 << 10


@pytest.mark.parametrize(
    ("environ", "installed", "want"),
    [
        ({"JAX_PLATFORMS": "cpu"}, {"libtpu"}, "cpu"),  # the variable decides
        ({"JAX_PLATFORMS": "tpu,cpu"}, set(), "tpu"),
        ({}, {"numpy", "jax"}, "cpu"),  # no accelerator plugin: JAX can only use the CPU
        ({}, {"jax", "libtpu"}, None),
        ({}, {"jax-cuda12-plugin"}, None),
        ({}, {"jax-rocm60-pjrt"}, None),
    ],
)
def test_expected_backend_from_jax_platforms_or_the_installed_plugins(environ, installed, want):
    assert host_memory.expected_backend(environ, installed) == want


@pytest.mark.parametrize("backend", ["tpu", "gpu", None])
def test_never_reexecutes_for_an_accelerator_backend(backend):
    """The tunable is a CPU measure: a TPU / GPU process (or one that may be) keeps its start."""
    env, why = _env({}, backend=backend)
    assert env is None and "not for the JAX backend" in why
