"""Pieces shared by the benchmark scripts: the checkout on sys.path, configs and training
shape presets, worker subprocesses, peak memory, output."""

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


def training_config(shape):
    """Training config of a shape preset: "paper" (configs/default.py), "synthetic"
    (configs/synthetic.py) or "tiny" (synthetic, 32x32 and tiny widths: a smoke test)."""
    if shape == "paper":
        return load_config("default")
    config = load_config("synthetic")
    if shape == "tiny":
        config.model.update(widths=(8, 8, 16), pfa_width=16, rotation_hidden=16,
                            confidence_hidden=(16, 8), num_bins=36)
        config.data.update(image_size=(32, 32), set_size=3)
        config.pretrain.batch_size = 4
        config.e2e.batch_size = 2
    elif shape != "synthetic":
        raise ValueError(f"unknown shape preset {shape!r}")
    return config


def random_batch(config, stage):
    """Random images (uint8 values as float32) `[B, N, H, W, 3]` and rotations `[B, N, 3, 3]`
    for one `stage` batch of `config`."""
    import jax
    import numpy as np

    from earnet_jax import geometry
    from earnet_jax.data import prepare

    n = 2 if stage == "pretrain" else config.data.set_size
    b = config[stage].batch_size
    h, w = prepare.image_hw(config.data.image_size)
    images = np.random.default_rng(0).integers(0, 256, (b, n, h, w, 3)).astype(np.float32)
    rotations = np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (b, n)))
    return dict(images=images, rotations=rotations)


def train_step_setup(shape, stage, layers=None):
    """`training.make_train_step` for a shape preset and stage, not yet compiled, with its
    inputs: `(net, step_fn, state, batch, variables)` on a mesh of all local devices.
    `layers` ("auto", "flax", "cpu"; None: the preset's) is `config.model.layers`, so that
    benchmarks/training.py and step_ablation.py can time one step per layer set."""
    import jax

    from earnet_jax import sharding as sharding_lib
    from earnet_jax import training
    from earnet_jax.data import prepare
    from earnet_jax.models import earnet as model_lib

    config = training_config(shape)
    if layers is not None:
        config.model.layers = layers
    mesh = sharding_lib.make_mesh()
    net = model_lib.build_model(config.model, mesh.devices.flat)  # as training.train
    host = random_batch(config, stage)
    # rbg key: threefry initialisers are slow to compile on CPU; weights do not matter.
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"),
                                         host["images"].shape[1],
                                         prepare.image_hw(config.data.image_size))
    batch = sharding_lib.global_batch(host, mesh)
    tx = training.make_optimizer(config[stage], config[stage].num_steps)
    # From host copies: the state is donated, `variables` stays usable by the caller.
    state = sharding_lib.replicate(training.init_state(jax.device_get(variables), tx, 0), mesh)
    return net, training.make_train_step(net, tx, stage, mesh), state, batch, variables


def run(main):
    """`absl.app.run(main)` with the CPU host settings of train.py and evaluate.py
    (`earnet_jax.cpu.process.tune_cpu_host`); worker subprocesses, JAX and PyTorch alike,
    inherit them (`GLIBC_TUNABLES=glibc.malloc.hugetlb=0` measures without huge pages)."""
    from absl import app

    from earnet_jax.cpu import process

    process.tune_cpu_host()
    app.run(main)


def host_memory_setting():
    """What `run` set, for a benchmark's header: GLIBC_TUNABLES and the kernel's THP mode."""
    import os

    from earnet_jax.cpu import process

    return (f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}, "
            f"THP {process.transparent_huge_pages_mode()}, "
            f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")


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


def layers_cell(row):
    """A table cell naming a row's layer set: "flax", or "auto->cpu" where "auto" was
    resolved; "-" for rows without one (PyTorch)."""
    if row.get("layers") is None:
        return "-"
    if row["layers"] == row["layers_resolved"]:
        return row["layers"]
    return f"{row['layers']}->{row['layers_resolved']}"
