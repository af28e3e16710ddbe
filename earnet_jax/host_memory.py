"""Transparent huge pages for XLA:CPU's host buffers, through glibc's malloc.

XLA:CPU allocates each execution's temporary buffer afresh (1.3 GB for the
paper-shape pretraining step) and glibc serves allocations that large with a new
mmap, so every step faults all its pages in again: 316k minor faults per step,
0.6-0.8 s of system time on the 2-core VM measured here. glibc's tunable
`glibc.malloc.hugetlb=1` (glibc >= 2.35) makes malloc ask for transparent huge
pages on its mappings (2 MiB pages: about 2k faults per step), which kernels in
THP mode `madvise` or `always` grant. glibc reads tunables only when a process
starts, so the entry points (train.py, evaluate.py, the benchmarks) re-execute
themselves with it before anything is allocated. A `GLIBC_TUNABLES` that already
names `glibc.malloc.hugetlb` is left alone (`glibc.malloc.hugetlb=0` opts out).
"""

import os
import platform
import re
import sys

TUNABLE = "glibc.malloc.hugetlb"
_THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"
_MIN_GLIBC = (2, 35)  # first glibc with the hugetlb tunable


def transparent_huge_pages_mode():
    """The kernel's THP mode ("always", "madvise" or "never"), or None where unknown."""
    try:
        with open(_THP_ENABLED) as f:
            match = re.search(r"\[(\w+)\]", f.read())
    except OSError:
        return None
    return match.group(1) if match else None


def _glibc_version():
    name, version = platform.libc_ver()
    if name != "glibc" or not re.fullmatch(r"\d+\.\d+.*", version):
        return None
    return tuple(int(part) for part in version.split(".")[:2])


def huge_pages_env(environ):
    """`environ` with `glibc.malloc.hugetlb=1` appended to GLIBC_TUNABLES, or None when
    there is nothing to change: the tunable is already set, glibc is missing or older
    than 2.35, or the kernel grants no transparent huge pages."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    if (TUNABLE in tunables or (_glibc_version() or (0, 0)) < _MIN_GLIBC
            or transparent_huge_pages_mode() not in ("always", "madvise")):
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join(filter(None, [tunables, f"{TUNABLE}=1"]))}


def reexec_with_huge_pages():
    """Replaces this process with the same command line (`sys.orig_argv`) under
    `huge_pages_env(os.environ)`, or returns when that is None (so at most once).
    Call it first thing in a script's entry point: the work before it is done twice."""
    env = huge_pages_env(os.environ)
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)
