"""cpu.process: the CPU host settings of the entry points. The re-execution with glibc's
huge-page tunable is checked against the kernel's own accounting of the process's huge
pages (/proc/self/smaps_rollup); the XLA flag against the environment it leaves."""

import subprocess
import sys
import textwrap

import pytest

from earnet_jax.cpu import process

_GRANTED = (process.huge_pages_env({}) is not None)
needs_thp = pytest.mark.skipif(not _GRANTED, reason="no glibc >= 2.35 with kernel THP here")

# Re-executes itself, then touches a 256 MiB block from malloc (not NumPy, which asks for
# huge pages itself) and prints its argv, its GLIBC_TUNABLES and the process's
# AnonHugePages (kB).
_SCRIPT = textwrap.dedent("""
    import ctypes, os, re, sys
    from earnet_jax.cpu import process
    print("started", flush=True)
    process.tune_cpu_host()
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    size = 256 << 20
    block = libc.malloc(size)
    ctypes.memset(block, 1, size)
    rollup = open("/proc/self/smaps_rollup").read()
    huge_kb = int(re.search(r"AnonHugePages:\\s+(\\d+) kB", rollup).group(1))
    last_byte = ctypes.string_at(block + size - 1, 1)
    print(os.environ.get("XLA_FLAGS"), flush=True)
    print(sys.argv[1:], os.environ.get("GLIBC_TUNABLES"), huge_kb, last_byte)
""")


def _run(tmp_path, subprocess_env, tunables=None):
    script = tmp_path / "reexec.py"
    script.write_text(_SCRIPT)
    env = dict(subprocess_env, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_backend_optimization_level=0")
    env.pop("GLIBC_TUNABLES", None)
    if tunables is not None:
        env["GLIBC_TUNABLES"] = tunables
    out = subprocess.run([sys.executable, str(script), "--flag=1", "arg"], env=env,
                         capture_output=True, text=True, check=True).stdout.splitlines()
    return out


def test_env_keeps_an_explicit_setting_and_other_tunables():
    assert process.huge_pages_env({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}) is None
    if _GRANTED:
        env = process.huge_pages_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2", "A": "b"})
        assert env == {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1",
                       "A": "b"}


@needs_thp
def test_reexec_gives_huge_pages_once_with_the_same_arguments(tmp_path, subprocess_env):
    started, again, xla_flags, last = _run(tmp_path, subprocess_env)
    # "started" twice: the first process, then the re-executed one (no third time).
    assert started == "started" and again == "started"
    assert xla_flags.split() == ["--xla_backend_optimization_level=0", f"{process.YNN_FLAG}="]
    argv, tunables, huge_kb, total = last.rsplit(" ", 3)
    assert argv == "['--flag=1', 'arg']" and tunables == "glibc.malloc.hugetlb=1"
    assert total == "b'\\x01'"
    assert int(huge_kb) >= 128 << 10  # at least half of the 256 MiB array in 2 MiB pages


@needs_thp
def test_opt_out_runs_once_without_huge_pages(tmp_path, subprocess_env):
    started, _, last = _run(tmp_path, subprocess_env, "glibc.malloc.hugetlb=0")
    assert started == "started"
    _, tunables, huge_kb, _ = last.rsplit(" ", 3)
    assert tunables == "glibc.malloc.hugetlb=0"
    if process.transparent_huge_pages_mode() == "madvise":
        assert int(huge_kb) < 16 << 10  # nothing asked for them


def test_xla_flag_is_added_once_and_only_for_checked_jaxlibs(monkeypatch):
    env = process.xla_flags_env({"XLA_FLAGS": "--a=1", "B": "c"})
    assert env == {"XLA_FLAGS": f"--a=1 {process.YNN_FLAG}=", "B": "c"}
    assert process.xla_flags_env(env) is None  # already set: left alone
    assert process.xla_flags_env({"XLA_FLAGS": f"{process.YNN_FLAG}=individual"}) is None
    monkeypatch.setattr(process, "_jaxlib_version", lambda: (9, 0))
    assert process.xla_flags_env({}) is None


def test_cpu_host_follows_jax_platforms():
    assert process.is_cpu_host({"JAX_PLATFORMS": "cpu"})
    assert not process.is_cpu_host({"JAX_PLATFORMS": "cuda,cpu"})
