"""The large-scale setup (paper Table 3, Fig. 6): whole scans through the sparse view
graph, `inference.predict_scene` and the sparse CARA; error, time and peak memory."""

import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax.averaging.options import CaraOptions
from earnet_jax.data import make_sets
from earnet_jax.evaluation import classical, figures, metrics, tables
from earnet_jax.evaluation import classical_frames as frames
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation.evaluator import Evaluator
from earnet_jax.evaluation.trained import data_root


def peak_rss_mb():
    """Peak resident memory of this process so far, MB (Linux `ru_maxrss` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_peak_mb():
    """Peak device memory in MB where the backend reports it (GPU), else None."""
    stats = jax.devices()[0].memory_stats()
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 2**20


class LargeEvaluator(Evaluator):
    """Large-scale setup (paper Table 3, Fig. 6): every test scan with more than
    `evals.large_min_frames` frames."""

    setup = "large"

    def run(self, model_config, variables):
        ev, cfg = self.evals, self.config.data
        root = data_root(self.config, self.workdir)
        scans, missing = make_sets.read_split(cfg.dataset, root, cfg.test_split,
                                              self.test_frame_range())
        scans = [s for s in scans if len(s.frames) > ev.large_min_frames]
        if ev.large_max_scans:
            scans = scans[:ev.large_max_scans]
        if not scans:
            raise ValueError(f"no {cfg.test_split} scan of {root} has more than "
                             f"{ev.large_min_frames} frames")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        results = dict(setup="large", min_frames=ev.large_min_frames,
                       frame_step=ev.large_frame_step, scans={}, missing=missing)
        md_rows = []
        for scan in scans:
            scan.frames = scan.frames[::ev.large_frame_step]
            figure = self.out_dir / f"frustums_{scan.scan_id.replace('/', '_')}.png"
            rows = self.evaluate_scan(model_config, variables, scan, figure)
            results["scans"][scan.scan_id] = rows
            md_rows += [(f"{scan.scan_id} {name}", r) for name, r in rows.items()]
        md = (f"## large: {cfg.dataset} {cfg.test_split}, scans with > {ev.large_min_frames} "
              "frames\n\n")
        md += tables.markdown_table(md_rows, ("num_cameras", "num_edges", "mean", "median",
                                              "nsnt", "time_s", "averaging_s", "peak_rss_mb",
                                              "device_peak_mb"))
        tables.write_results(self.out_dir, results, md)
        return results

    def evaluate_scan(self, model_config, variables, scan, figure_path=None):
        """EAR-Net (and optionally the classical baseline) on one whole scan.

        Images are decoded from disk on demand and features kept on the host
        (`inference.predict_scene`), so memory is O(frames + edges). time_s is
        the wall time of `predict_scene` (encoder, pair head over the view graph,
        sparse CARA; compilation included, as it is paid once per scene);
        averaging_s is a second, warm `sparse_cara` on its outputs.
        Returns dict of rows: name -> dict(mean, median, acc10, ns, nt,
        num_cameras, num_edges, time_s, averaging_s, peak_rss_mb, device_peak_mb);
        the identity row has no timings.
        """
        from earnet_jax import inference
        from earnet_jax.averaging import sparse as sparse_averaging
        from earnet_jax.data import overlap as overlap_lib
        from earnet_jax.data import sampling
        from earnet_jax.data.prepare import load_image

        ev = self.evals
        clouds = overlap_lib.frame_clouds(scan)
        edges = sampling.view_graph(clouds)
        del clouds
        gt = np.stack([f.rotation for f in scan.frames]).astype(np.float32)
        paths = [f.image_path for f in scan.frames]
        size = self.config.data.image_size
        keep_aspect = self.config.data.get("keep_aspect_ratio", False)
        start = time.perf_counter()
        rotations, rel, conf, ok = inference.predict_scene(
            variables, model_config, lambda k: load_image(paths[k], size, keep_aspect), edges,
            num_images=len(paths))
        total_s = time.perf_counter() - start
        start = time.perf_counter()
        jax.block_until_ready(sparse_averaging.sparse_cara(
            edges[:, 0], edges[:, 1], rel, conf, len(paths),
            CaraOptions.from_model_config(model_config)).rotations)
        averaging_s = time.perf_counter() - start
        errors = np.asarray(metrics.rotation_errors_deg(jnp.asarray(rotations), jnp.asarray(gt)))
        acc = metrics.ErrorAccumulator()
        acc.add(errors[None], np.array([ok]))
        row = dict(acc.summary(), num_cameras=len(paths), num_edges=len(edges), time_s=total_s,
                   averaging_s=averaging_s, peak_rss_mb=peak_rss_mb(),
                   device_peak_mb=device_peak_mb())
        identity = metrics.ErrorAccumulator()
        identity.add(np.asarray(evaluation.identity_errors_deg(gt))[None], np.array([True]))
        rows = {"EAR-Net": row,
                evaluation.IDENTITY_NAME: dict(identity.summary(), num_cameras=len(paths),
                                               num_edges=len(edges))}
        if figure_path is not None:
            centers = np.stack([f.pose[:3, 3] for f in scan.frames])
            figures.plot_frustums(rotations, gt, centers, figure_path, every=ev.frustum_every,
                                  text=f"EAR-Net: mean {row['mean']:.1f} / median "
                                       f"{row['median']:.1f} deg, {total_s:.1f} s")
        if ev.large_classical:
            lookup = frames.FrameLookup(scan.frames)
            shape = lookup.image(scan.frames[0]).shape  # the frames of a scan share one size
            ks = np.stack([lookup.intrinsics(f, shape) for f in scan.frames])
            start = time.perf_counter()
            result = classical.classical_image_set(frames.DecodedFrames(scan.frames), ks, edges,
                                                   num_features=ev.classical_features)
            acc = metrics.ErrorAccumulator()
            err = metrics.rotation_errors_deg(jnp.asarray(result.rotations, jnp.float32),
                                              jnp.asarray(gt))
            acc.add(np.asarray(err)[None], np.array([result.ok]))
            rows[evaluation.CLASSICAL_NAME] = dict(
                acc.summary(), num_cameras=len(paths), num_edges=len(edges),
                time_s=time.perf_counter() - start, model_s=result.model_seconds,
                averaging_s=result.averaging_seconds, failed_pairs=result.num_failed_pairs)
        return rows
