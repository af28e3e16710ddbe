"""Pieces shared by the benchmark scripts: worker subprocesses, peak memory, output."""

import json
import resource
import subprocess
import sys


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
