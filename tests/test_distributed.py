"""Multi-process training on localhost: 2 processes x 4 CPU devices (jax.distributed, gloo
collectives) against 1 process x 8 devices, a 2-process checkpoint resumed by 1 process
with 2 devices, and the Grain shards of the processes.

Every run is a subprocess (devices and the distributed runtime are fixed per process),
sharing one persistent compilation cache like tests/test_training.py.
"""

import json
import pathlib
import runpy
import shutil
import socket
import subprocess
import sys

import jax
import numpy as np
from absl import flags

from earnet_jax import checkpointing, training
from earnet_jax.data import make_sets, pipeline, sources

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny_test.py"
TIMEOUT_S = 300


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(args, env, num_processes, devices_per_process):
    """Starts `num_processes` copies of `python args...` (process k gets the distributed
    flags for id k) and waits for all; returns their stderr texts."""
    port = _free_port()
    procs = []
    for k in range(num_processes):
        extra = ([] if num_processes == 1 else
                 ["--config.distributed=True", f"--config.coordinator_address=localhost:{port}",
                  f"--config.num_processes={num_processes}", f"--config.process_id={k}"])
        procs.append(subprocess.Popen(
            [sys.executable, *map(str, args), *extra], cwd=REPO, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env=dict(env, JAX_NUM_CPU_DEVICES=str(devices_per_process))))
    outputs = []
    for proc in procs:
        try:
            _, err = proc.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            raise
        outputs.append(err)
    for proc, err in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, err[-4000:]
    return outputs


def _train_args(root, workdir):
    # The layouts sum gradients in other orders, so they agree to rounding only, and Adam
    # turns a near-zero gradient's rounding into a step of up to the learning rate: a
    # small one keeps such steps far below the 1e-5 the parameters are compared at.
    # No colour jitter: its clipping at 255 makes flat patches whose max-pooling ties each
    # layout's rounding breaks its own way, a different subgradient (3e-4 in conv1's
    # gradient on an Intel Xeon). The shard test checks the jitter factors across processes.
    return ["train.py", "--config", TINY, f"--config.data.root={root}", "--config.stages=e2e",
            "--config.e2e.batch_size=8", "--config.e2e.num_steps=3",
            "--config.e2e.learning_rate=1e-4", "--config.data.augment=False",
            "--config.eval_batch_size=8", "--config.checkpoint_every_steps=1",
            "--config.final_eval=False", "--workdir", workdir]


def _max_diff(a, b):
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(x - y))), a, b)))


def test_two_processes_train_like_one_process_with_all_devices(tmp_path, tiny_dataset_root,
                                                                subprocess_env):
    _launch(_train_args(tiny_dataset_root, tmp_path / "one"), subprocess_env, 1, 8)
    (tmp_path / "two").mkdir()
    # Both processes must find the prepared data: process 0 makes it, the others wait.
    errs = _launch(_train_args(tiny_dataset_root, tmp_path / "two"), subprocess_env, 2, 4)
    assert "devices: 8 (cpu), processes: 2" in errs[0]
    one = checkpointing.load_variables(tmp_path / "one" / "models" / "e2e")
    two = checkpointing.load_variables(tmp_path / "two" / "models" / "e2e")
    assert _max_diff(one, two) < 1e-5, _max_diff(one, two)
    # The 2 processes' run as if it had crashed after its step-2 checkpoint (it keeps the
    # newest 2: steps 2 and 3): 1 process with 2 devices resumes that checkpoint (state
    # resharded, data position converted) and must end where the others did.
    shutil.copytree(tmp_path / "two", tmp_path / "moved")
    ckpt_dir = tmp_path / "moved" / "checkpoints" / "e2e"
    assert {p.name for p in ckpt_dir.iterdir() if p.name.isdigit()} == {"2", "3"}
    shutil.rmtree(ckpt_dir / "3")
    shutil.rmtree(tmp_path / "moved" / "models" / "e2e")
    errs = _launch(_train_args(tiny_dataset_root, tmp_path / "moved"), subprocess_env, 1, 2)
    assert "written by another number of processes" in errs[0]
    assert "[e2e] resumed" in errs[0] and "at step 2" in errs[0]
    moved = checkpointing.load_variables(tmp_path / "moved" / "models" / "e2e")
    assert _max_diff(one, moved) < 1e-5, _max_diff(one, moved)


def shard_worker(root, workdir, out, *argv):
    """One process of the shard check: writes the set ids of its first pass to `out`, and
    the jitter factors of its training sets."""
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.root = root
    kwargs = dict(a.removeprefix("--config.").split("=", 1) for a in argv)
    if kwargs:  # launched as one of several processes
        training.sharding_lib.initialize_distributed(
            True, kwargs["coordinator_address"], int(kwargs["num_processes"]),
            int(kwargs["process_id"]))
    sources.prepare_data(config, workdir)
    index = sources.prepared_index(config, workdir, "train")
    all_sets = make_sets.load_index(index)["rotations"].astype(np.float32)
    total, count = len(all_sets), jax.process_count()
    seen = {}
    for train in (True, False):
        # Train: this process's part of the first shuffled epoch; eval: its whole pass.
        take = total // count if train else len(range(jax.process_index(), total, count))
        ds = pipeline.make_dataset(index, image_size=config.data.image_size, batch_size=1,
                                   seed=3, train=train)
        ids, jitter = [], []
        for k, batch in enumerate(ds):
            if k == take:
                break
            match = np.all(all_sets == batch["rotations"][0][None], axis=(1, 2, 3))
            ids.append(int(np.flatnonzero(match)[0]))
            if train:
                jitter.append(batch["jitter"][0].tolist())
        seen["train" if train else "eval"] = ids
        if train:
            seen["jitter"] = jitter
    pathlib.Path(f"{out}.{jax.process_index()}.json").write_text(
        json.dumps(dict(seen, total=len(all_sets))))


def test_grain_shards_of_two_processes_are_disjoint_and_cover(tmp_path, tiny_dataset_root,
                                                              subprocess_env):
    out = tmp_path / "shards"
    _launch([__file__, "shard_worker", tiny_dataset_root, tmp_path / "w", out], subprocess_env,
            2, 1)
    parts = [json.loads(pathlib.Path(f"{out}.{k}.json").read_text()) for k in (0, 1)]
    # Each training set carries the jitter factors it has in one process's stream.
    _launch([__file__, "shard_worker", tiny_dataset_root, tmp_path / "w1", tmp_path / "one"],
            subprocess_env, 1, 1)
    one = json.loads(pathlib.Path(f"{tmp_path / 'one'}.0.json").read_text())
    factors = dict(zip(one["train"], map(tuple, one["jitter"]), strict=True))
    for part in parts:
        assert [factors[i] for i in part["train"]] == list(map(tuple, part["jitter"]))
    total = parts[0]["total"]
    assert total >= 2
    for kind in ("train", "eval"):  # one shuffled epoch, and the eval pass
        a, b = (set(p[kind]) for p in parts)
        assert len(a) == len(parts[0][kind]) and len(b) == len(parts[1][kind])  # no repeats
        assert not a & b
        assert len(a | b) == (2 * (total // 2) if kind == "train" else total)
    assert set(parts[0]["eval"]) | set(parts[1]["eval"]) == set(range(total))


if __name__ == "__main__":
    globals()[sys.argv[1]](*sys.argv[2:])
