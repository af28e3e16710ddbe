"""Pieces shared by the benchmark scripts: the checkout on sys.path, configs, worker
subprocesses, peak memory, output."""

import json
import pathlib
import resource
import runpy
import subprocess
import sys
import time

# Benchmarks run as scripts (sys.path[0] is benchmarks/): the checkout's root makes its
# configs (which import their base from `configs`) and, uninstalled, earnet_jax importable.
ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))


def load_config(name):
    """`get_config()` of configs/<name>.py."""
    return runpy.run_path(str(ROOT / "configs" / f"{name}.py"))["get_config"]()


def peak_rss_mb():
    """Peak resident memory of this process, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def run_worker(script, kind, argv):
    """Runs `python script --worker=kind *argv` and returns the JSON of its last stdout line,
    so that every measurement has a fresh process (its own compile caches and peak RSS)."""
    done = subprocess.run([sys.executable, script, f"--worker={kind}", *argv],
                          capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"{kind} worker {argv} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def emit(table, results, json_out=None):
    """Prints the table and the JSON document, and writes the JSON to `json_out` if given."""
    print(table)
    print(json.dumps(results, indent=2))
    if json_out:
        with open(json_out, "w") as f:
            json.dump(results, f, indent=2)


def cpu_name():
    """The CPU model (`lscpu`, else /proc/cpuinfo), to quote beside measured speeds."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def call_times(fn, warmup, calls, max_seconds=None):
    """Seconds of each of `calls` calls of `fn()` (which must block until done) after
    `warmup` untimed ones; with `max_seconds`, stops once that much timed time has passed
    (after at least 2 calls)."""
    for _ in range(warmup):
        fn()
    times = []
    start_all = time.perf_counter()
    while len(times) < max(calls, 1):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
        if (max_seconds is not None and len(times) >= 2
                and time.perf_counter() - start_all > max_seconds):
            break
    return times
