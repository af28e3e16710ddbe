"""Sharded data preparation at scale (earnet_jax.data.shards): what one scan costs at
ScanNet's resolutions, wall time with 1 and 2 workers on the same scans, bytes written,
loader sets/s from the shards (0 and 2 Grain workers) and the loader's peak memory over a
dataset many times its read-ahead; then the time for the paper's 1513 scans on 1, 8 and
64 hosts, extrapolated from the per-scan cost.

    python benchmarks/prepare_scale.py [--scans 40] [--frames 170] [--json_out FILE]

The scans are the synthetic generator's cheap mode (`--render_size` colour, depth at
ScanNet's 640x480). The per-scan cost at ScanNet's resolutions is measured on a copy of
one scan whose colour images are upsampled to 1296x968 JPEGs (what the preparation then
decodes). "1 worker" is one `python -m earnet_jax.data.shards` process; "2 shards" are two
of them at once (`--shard k --num_shards 2`, as in an array job); "1 process, 2 workers"
is one process with a pool of 2.
"""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import common
import cv2
import numpy as np
from absl import flags

from earnet_jax.data import pipeline, prepare, scannet, shards, synthetic

flags.DEFINE_string("out", None, "Work folder (default: a temporary one, removed after).")
flags.DEFINE_integer("scans", 40, "Generated scans.")
flags.DEFINE_integer("frames", 170, "Frames per scan (ScanNet at every 10th frame: ~170).")
flags.DEFINE_string("render_size", "160x120", "Generated colour size WxH (cheap mode).")
flags.DEFINE_string("depth_size", "640x480", "Depth size WxH (ScanNet's).")
flags.DEFINE_string("scannet_colour", "1296x968", "Colour size WxH of the per-scan cost row.")
flags.DEFINE_integer("image_size", 256, "Training resolution (square; the paper's 256).")
flags.DEFINE_integer("sets_per_scan", 150, "Sets per scan (the paper's 150).")
flags.DEFINE_integer("batch_size", 8, "Sets per loader batch (the paper's e2e batch).")
flags.DEFINE_integer("loader_batches", 150, "Batches timed per loader row.")
flags.DEFINE_integer("scannet_scans", 1513, "Scans of the extrapolation (train + val).")
flags.DEFINE_string("json_out", "benchmarks/prepare_scale.json", "JSON results file.")
flags.DEFINE_string("worker", None, "Internal: run one loader measurement.")
flags.DEFINE_string("manifest", None, "Internal: the loader worker's manifest.")
flags.DEFINE_integer("grain_workers", 0, "Internal: the loader worker's Grain workers.")
FLAGS = flags.FLAGS
# The loader's stated memory bound: its peak RSS (and each Grain worker's) grows by at most
# this many times its read-ahead (`pipeline.READ_AHEAD` batches) over its start.
RSS_BOUND = 2


def _settings(root):
    return shards.settings("synthetic", root, "train", image_size=FLAGS.image_size,
                           sets_per_scan=FLAGS.sets_per_scan)


def _shards_command(root, out, shard=0, num_shards=1, num_workers=1):
    return [sys.executable, "-m", "earnet_jax.data.shards", "--dataset=synthetic",
            f"--root={root}", "--split=train", f"--out={out}",
            f"--image_size={FLAGS.image_size}", f"--sets_per_scan={FLAGS.sets_per_scan}",
            f"--shard={shard}", f"--num_shards={num_shards}", f"--num_workers={num_workers}"]


def _timed_run(commands):
    """Runs the commands at once; returns the wall seconds until all have finished."""
    start = time.perf_counter()
    procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for c in commands]
    for proc in procs:
        _, err = proc.communicate()
        if proc.returncode:
            raise RuntimeError(f"shards command failed:\n{err[-3000:]}")
    return time.perf_counter() - start


def _folder_bytes(path):
    return sum(f.stat().st_size for f in pathlib.Path(path).rglob("*") if f.is_file())


def _upsampled_scan(root, work, colour_size):
    """A one-scan ScanNet-layout root whose colour images are `colour_size` JPEGs."""
    name = synthetic.scan_name(0)
    big = work / "scannet_res"
    shutil.rmtree(big, ignore_errors=True)
    shutil.copytree(root / "scans" / name, big / "scans" / name)
    (big / "scannetv2_train.txt").write_text(f"{name}\n")
    w, h = colour_size
    for jpg in (big / "scans" / name / "color").glob("*.jpg"):
        image = cv2.resize(cv2.imread(str(jpg)), (w, h), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(jpg), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    k4 = np.eye(4)
    k4[:3, :3] = synthetic.default_intrinsics(w, h)
    np.savetxt(big / "scans" / name / "intrinsic" / "intrinsic_color.txt", k4)
    return big


def _scan_cost(root, work):
    """Seconds of one scan's index (read, overlaps, sampling) and preparation (decode,
    resize, write), in this process, one thread."""
    config = _settings(root)
    name = scannet.split_scans(root, "train")[0]
    start = time.perf_counter()
    scan, sets, index = shards.index_scan(config, name)
    index_s = time.perf_counter() - start
    start = time.perf_counter()
    arrays = prepare.decode_images(index, work / "cost.npy", config["image_size"],
                                   num_threads=1)
    prepare_s = time.perf_counter() - start
    colour = cv2.imread(scan.frames[0].image_path).shape[:2]
    depth = cv2.imread(scan.frames[0].depth_path, cv2.IMREAD_UNCHANGED).shape[:2]
    return dict(frames=len(scan.frames), sets=len(sets),
                images=int(arrays["image_idx"].max()) + 1 if sets else 0,
                colour_hw=list(colour), depth_hw=list(depth), index_s=index_s,
                prepare_s=prepare_s)


def _children_peak_rss_mb():
    """Largest peak resident memory (VmHWM) among this process's live children, MB."""
    peaks = [0.0]
    for task in pathlib.Path(f"/proc/{os.getpid()}/task").iterdir():
        for pid in (task / "children").read_text().split():
            for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peaks.append(int(line.split()[1]) / 1024)
    return max(peaks)


def _loader_worker():
    """One loader row in a fresh process: sets/s and peak RSS (this process and its Grain
    workers) before and after reading."""
    read_ahead = dict(pipeline.READ_AHEAD)
    ds = pipeline.make_dataset(FLAGS.manifest, image_size=FLAGS.image_size,
                               batch_size=FLAGS.batch_size, seed=0, train=True,
                               num_workers=FLAGS.grain_workers, **read_ahead)
    it = iter(ds)
    for _ in range(5):  # start-up: workers, first reads
        next(it)
    rss_start = common.peak_rss_mb()
    start = time.perf_counter()
    for _ in range(FLAGS.loader_batches):
        next(it)
    seconds = time.perf_counter() - start
    children = _children_peak_rss_mb()
    image_mb = FLAGS.image_size ** 2 * 3 * 7 / 2**20
    print(json.dumps(dict(
        grain_workers=FLAGS.grain_workers, sets_per_s=FLAGS.loader_batches * FLAGS.batch_size
        / seconds, peak_rss_mb_start=rss_start, peak_rss_mb=common.peak_rss_mb(),
        peak_rss_children_mb=children,
        read_ahead_mb=read_ahead["prefetch_batches"] * FLAGS.batch_size * image_mb,
        sets_read=FLAGS.loader_batches * FLAGS.batch_size)))


def main(argv):
    del argv
    if FLAGS.worker == "loader":
        _loader_worker()
        return
    work = pathlib.Path(FLAGS.out or tempfile.mkdtemp(prefix="prepare_scale_"))
    work.mkdir(parents=True, exist_ok=True)
    root = work / "scans"
    results = dict(cpu=common.cpu_name(), cores=os.cpu_count(), scans=FLAGS.scans,
                   frames=FLAGS.frames, render_size=FLAGS.render_size,
                   depth_size=FLAGS.depth_size, image_size=FLAGS.image_size,
                   sets_per_scan=FLAGS.sets_per_scan)
    try:
        start = time.perf_counter()
        if not (root / "scannetv2_train.txt").is_file():
            synthetic.generate_dataset(root, num_scans=FLAGS.scans, num_frames=FLAGS.frames,
                                       size=synthetic.parse_size(FLAGS.render_size),
                                       depth_size=synthetic.parse_size(FLAGS.depth_size), seed=0)
            names = [synthetic.scan_name(k) for k in range(FLAGS.scans)]
            (root / "scannetv2_train.txt").write_text("".join(f"{n}\n" for n in names))
        results["generate_s"] = time.perf_counter() - start
        _scan_cost(root, work)  # untimed: JAX's first calls (the poses' SO(3) projection)
        results["scan_cost_generated"] = _scan_cost(root, work)
        big = _upsampled_scan(root, work, synthetic.parse_size(FLAGS.scannet_colour))
        results["scan_cost_scannet"] = _scan_cost(big, work)

        runs = {
            "1 worker": [_shards_command(root, work / "one")],
            "2 shards": [_shards_command(root, work / "two", k, 2) for k in range(2)],
            "1 process, 2 workers": [_shards_command(root, work / "pool", num_workers=2)],
        }
        for folder in ("one", "two", "pool"):  # an earlier run's shards would be reused
            shutil.rmtree(work / folder, ignore_errors=True)
        walls = {label: _timed_run(commands) for label, commands in runs.items()}
        results["wall_s"] = walls
        manifests = {label: json.loads((work / folder / shards.MANIFEST).read_text())
                     for label, folder in zip(runs, ("one", "two", "pool"), strict=True)}
        results["same_sets"] = all(m == manifests["1 worker"] for m in manifests.values())
        one = manifests["1 worker"]
        results["num_sets"] = one["num_sets"]
        results["bytes_written"] = _folder_bytes(work / "one")

        loader = [common.run_worker(__file__, "loader", [
            f"--manifest={work / 'one' / shards.MANIFEST}", f"--grain_workers={n}",
            f"--image_size={FLAGS.image_size}", f"--batch_size={FLAGS.batch_size}",
            f"--loader_batches={FLAGS.loader_batches}"]) for n in (0, 2)]
        results["loader"] = loader
    finally:
        if FLAGS.out is None:
            shutil.rmtree(work, ignore_errors=True)

    lines = [f"CPU: {results['cpu']} ({results['cores']} cores); {FLAGS.scans} scans x "
             f"{FLAGS.frames} frames, colour {FLAGS.render_size}, depth {FLAGS.depth_size}, "
             f"{FLAGS.sets_per_scan} sets per scan at {FLAGS.image_size}^2 "
             f"(generated in {results['generate_s']:.0f} s)", "",
             "| one scan | frames | sets | images | index (s) | preparation (s) |",
             "|---|---:|---:|---:|---:|---:|"]
    for key, label in (("scan_cost_generated", f"generated ({FLAGS.render_size} colour)"),
                       ("scan_cost_scannet", f"ScanNet resolutions ({FLAGS.scannet_colour} "
                                             f"colour, {FLAGS.depth_size} depth)")):
        c = results[key]
        lines.append(f"| {label} | {c['frames']} | {c['sets']} | {c['images']} | "
                     f"{c['index_s']:.2f} | {c['prepare_s']:.2f} |")
    base = walls["1 worker"]
    lines += ["", f"| preparation of {FLAGS.scans} scans | wall (s) | x of 1 worker |",
              "|---|---:|---:|"]
    lines += [f"| {label} | {wall:.1f} | {wall / base:.2f} |" for label, wall in walls.items()]
    lines += ["", f"sets: {results['num_sets']}, the same in every run: {results['same_sets']}; "
              f"written: {results['bytes_written'] / 2**30:.2f} GiB "
              f"({results['bytes_written'] / max(results['num_sets'], 1) / 2**10:.0f} KiB a set)",
              "", "| loader from the shards | sets/s | peak RSS (MB) before -> after | "
              "workers' peak RSS (MB) | read-ahead (MB) | sets read |",
              "|---|---:|---:|---:|---:|---:|"]
    bound_ok = all(max(r["peak_rss_mb"] - r["peak_rss_mb_start"],
                       r["peak_rss_children_mb"] - r["peak_rss_mb_start"]) <= RSS_BOUND
                   * r["read_ahead_mb"] for r in loader)
    results["rss_bound_holds"] = bound_ok
    for row in loader:
        lines.append(f"| {row['grain_workers']} Grain workers | {row['sets_per_s']:.0f} | "
                     f"{row['peak_rss_mb_start']:.0f} -> {row['peak_rss_mb']:.0f} | "
                     f"{row['peak_rss_children_mb']:.0f} | {row['read_ahead_mb']:.0f} | "
                     f"{row['sets_read']} |")
    lines.append(f"dataset {results['bytes_written'] / 2**20:.0f} MB; peak RSS of the loader "
                 f"and of each worker within {RSS_BOUND} x read-ahead of the loader's at the "
                 f"start: {bound_ok}; a training step of {FLAGS.batch_size} sets at r steps/s "
                 f"consumes {FLAGS.batch_size} r sets/s")
    scan_s = results["scan_cost_scannet"]["index_s"] + results["scan_cost_scannet"]["prepare_s"]
    speedup = base / walls["2 shards"]
    lines += ["", f"| {FLAGS.scannet_scans} ScanNet scans, {scan_s:.1f} s a scan on one core | "
              f"hours, 1 core a host | hours, {os.cpu_count()} cores a host "
              f"(measured {speedup:.2f}x) |", "|---|---:|---:|"]
    extrapolation = {}
    for hosts in (1, 8, 64):
        single = FLAGS.scannet_scans * scan_s / hosts / 3600
        extrapolation[hosts] = dict(one_core_h=single, all_cores_h=single / speedup)
        lines.append(f"| {hosts} hosts | {single:.2f} | {single / speedup:.2f} |")
    results["extrapolation"] = extrapolation
    common.emit("\n".join(lines), results, FLAGS.json_out)


if __name__ == "__main__":
    common.run(main)
