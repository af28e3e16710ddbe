"""CPU host settings that the entry points apply (`tune_cpu_host`), never an import.

Two settings, both measured by `python benchmarks/training.py` and
`benchmarks/inference.py` (their JSON records which were on):

- XLA flag `--xla_cpu_experimental_ynn_fusion_type=` (empty: no YNNPACK fusions).
  XLA:CPU hands convolutions and matmuls to YNNPACK fusions by default; on the CPUs
  measured here its own kernels were faster. The flag is experimental, so it is
  set only for the jaxlib versions it was checked on (`_YNN_FLAG_JAXLIBS`): another
  jaxlib could reject an unknown flag and abort.
- Transparent huge pages for XLA:CPU's host buffers, through glibc's malloc. XLA:CPU
  allocates each execution's temporary buffer afresh and glibc serves allocations
  that large with a new mmap, so every step faults all its pages in again (4 KiB
  at a time). glibc's tunable `glibc.malloc.hugetlb=1` (glibc >= 2.35) makes malloc
  ask for transparent huge pages on its mappings, which kernels in THP mode
  `madvise` or `always` grant. glibc reads tunables only when a process starts, so
  the process re-executes itself with it. A `GLIBC_TUNABLES` that already names
  `glibc.malloc.hugetlb` is left alone (`glibc.malloc.hugetlb=0` opts out).

Both only on CPU hosts (`is_cpu_host`: no GPU/TPU plugin, or JAX_PLATFORMS=cpu), and
both reach the entry point's child processes (Grain workers) through the environment.
train.py and evaluate.py call `tune_cpu_host()` unless `--nocpu_host_tuning`.
"""


import importlib.metadata
import os
import platform
import re
import sys

TUNABLE = "glibc.malloc.hugetlb"
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
_YNN_FLAG_JAXLIBS = ((0, 10),)  # (major, minor) of the jaxlibs that know the flag
# Distributions whose presence means JAX may pick an accelerator.
_ACCELERATOR_PLUGINS = ("jax-cuda12-plugin", "jax-cuda13-plugin", "jax-rocm60-plugin",
                        "jax-rocm7-plugin", "libtpu", "libtpu-nightly")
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


def is_cpu_host(environ=None):
    """Whether JAX will run on the CPU here: JAX_PLATFORMS is "cpu", or it is unset and no
    GPU / TPU plugin is installed. Decided without starting a JAX backend."""
    environ = os.environ if environ is None else environ
    platforms = environ.get("JAX_PLATFORMS", "")
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    for name in _ACCELERATOR_PLUGINS:
        try:
            importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            continue
        return False
    return True


def _jaxlib_version():
    import jaxlib

    match = re.match(r"(\d+)\.(\d+)", jaxlib.__version__)
    return (int(match.group(1)), int(match.group(2))) if match else None


def xla_flags_env(environ):
    """`environ` with the YNNPACK fusions turned off in XLA_FLAGS, or None when there is
    nothing to change: XLA_FLAGS already names the flag, or this jaxlib is not one the
    flag was checked on."""
    flags = environ.get("XLA_FLAGS", "")
    if YNN_FLAG in flags or _jaxlib_version() not in _YNN_FLAG_JAXLIBS:
        return None
    return {**environ, "XLA_FLAGS": f"{flags} {YNN_FLAG}=".strip()}


def apply_xla_flags():
    """On a CPU host, puts `xla_flags_env`'s XLA_FLAGS into `os.environ` (for a process
    that has not started JAX's CPU backend yet). Returns whether it changed them."""
    env = xla_flags_env(os.environ) if is_cpu_host() else None
    if env is not None:
        os.environ["XLA_FLAGS"] = env["XLA_FLAGS"]
    return env is not None


def tune_cpu_host():
    """On a CPU host: sets the XLA flag above in `os.environ`, then replaces this process
    with the same command line (`sys.orig_argv`) under `huge_pages_env` where huge pages
    are granted (so at most once). Elsewhere a no-op. Call it in an entry point before
    JAX computes anything: XLA reads its flags when it creates the CPU backend, and the
    work done before a re-execution is done twice."""
    if not is_cpu_host():
        return
    apply_xla_flags()
    env = huge_pages_env(os.environ)
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)
