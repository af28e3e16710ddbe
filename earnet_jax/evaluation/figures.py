"""Figures of the evaluation (matplotlib, Agg backend; every function writes one file).

- `plot_error_vs_confidence`: relative-rotation error against predicted
  confidence in 20 equal bins over [0, 1] (paper Fig. 9).
- `plot_set_matrices`: N x N confidence and error matrices of one image set,
  outlier images marked in red (paper Figs. 8 and 10).
- `plot_frustums`: estimated (cyan) and ground-truth (red) camera pyramids of
  a large scene at the ground-truth camera centres, after gauge alignment
  (paper Fig. 6), in 3D or top-down.
- `plot_corruption_curves`: error against the number k of appended outlier
  images for several variants (paper Fig. 7).
"""

import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from earnet_jax import geometry  # noqa: E402

ESTIMATE_COLOR = "c"
TRUTH_COLOR = "r"


def confidence_bins(confidences, errors, num_bins=20):
    """Groups pairs by confidence into `num_bins` equal bins over [0, 1].

    confidences: `[M]` in [0, 1]; errors: `[M]` degrees (non-finite entries
    are dropped). Bin k holds `k/B <= c < (k+1)/B`, the last bin also c = 1.
    Returns dict(edges `[B+1]`, centers `[B]`, mean `[B]`, median `[B]`,
    count `[B]` int); mean / median are NaN for empty bins.
    """
    c = np.asarray(confidences, np.float64).ravel()
    e = np.asarray(errors, np.float64).ravel()
    keep = np.isfinite(c) & np.isfinite(e)
    c, e = c[keep], e[keep]
    edges = np.linspace(0.0, 1.0, num_bins + 1)
    index = np.clip(np.floor(c * num_bins).astype(np.int64), 0, num_bins - 1)
    mean = np.full(num_bins, np.nan)
    median = np.full(num_bins, np.nan)
    count = np.bincount(index, minlength=num_bins)
    for k in np.flatnonzero(count):
        mean[k] = e[index == k].mean()
        median[k] = np.median(e[index == k])
    return dict(edges=edges, centers=0.5 * (edges[:-1] + edges[1:]), mean=mean, median=median,
                count=count)


def plot_error_vs_confidence(confidences, errors, path, num_bins=20, title=None):
    """Mean and median relative-rotation error per confidence bin (Fig. 9).

    confidences, errors: `[M]` (errors in degrees). Writes `path`; returns the
    `confidence_bins` dict.
    """
    stats = confidence_bins(confidences, errors, num_bins)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    width = 1.0 / num_bins
    ax.bar(stats["centers"], np.nan_to_num(stats["mean"]), width * 0.9, label="mean",
           color="tab:blue", alpha=0.7)
    ax.plot(stats["centers"], stats["median"], "o-", color="tab:orange", label="median")
    ax.set_xlim(0, 1)
    ax.set_xlabel("confidence")
    ax.set_ylabel("relative rotation error (deg)")
    ax.set_title(title or f"{int(stats['count'].sum())} pairs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return stats


def plot_set_matrices(confidences, errors, path, outliers=(), title=None):
    """Confidence and error matrices of one set, values written in the cells (Figs. 8, 10).

    confidences, errors: `[N, N]` symmetric (errors in degrees; the diagonal
    is ignored). outliers: indices of appended outlier images, whose labels
    are drawn in red. Writes `path`.
    """
    conf = np.array(confidences, np.float64)
    err = np.array(errors, np.float64)
    n = conf.shape[0]
    diag = np.eye(n, dtype=bool)
    conf[diag] = np.nan
    err[diag] = np.nan
    outliers = set(int(o) for o in outliers)
    size = max(4.0, 0.55 * n)
    fig, axes = plt.subplots(1, 2, figsize=(2 * size + 1, size))
    # (axis, values, title, colour map, range, format, colour map is dark at the low end)
    panels = ((axes[0], conf, "confidence", "viridis", (0.0, 1.0), "{:.2f}", True),
              (axes[1], err, "error (deg)", "magma_r", (0.0, max(1.0, np.nanmax(err))), "{:.1f}",
               False))
    for ax, values, label, cmap, (lo, hi), fmt, dark_low in panels:
        im = ax.imshow(values, cmap=cmap, vmin=lo, vmax=hi)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        ax.set_title(label)
        ax.set_xticks(range(n), [str(k + 1) for k in range(n)])
        ax.set_yticks(range(n), [str(k + 1) for k in range(n)])
        for tick_labels in (ax.get_xticklabels(), ax.get_yticklabels()):
            for k, tick in enumerate(tick_labels):
                if k in outliers:
                    tick.set_color("red")
        if n <= 12:
            for a in range(n):
                for b in range(n):
                    if a != b:
                        low = values[a, b] < lo + 0.5 * (hi - lo)
                        ax.text(b, a, fmt.format(values[a, b]), ha="center", va="center",
                                fontsize=7, color="w" if low == dark_low else "k")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def frustum_lines(rotations, centers, scale, aspect=4 / 3):
    """Line segments of camera pyramids in world coordinates.

    rotations: `[N, 3, 3]` world-to-camera; centers: `[N, 3]` world positions.
    A pyramid has its apex at the centre and a base at depth `scale`.
    Returns `[N, 8, 2, 3]`: 4 apex-to-corner edges and 4 base edges.
    """
    half_h = 0.4 * scale
    half_w = aspect * half_h
    corners_cam = np.array([[-half_w, -half_h, scale], [half_w, -half_h, scale],
                            [half_w, half_h, scale], [-half_w, half_h, scale]])
    # World point of camera point x: R^T x + c.
    corners = np.einsum("nji,kj->nki", rotations, corners_cam) + centers[:, None]  # [N, 4, 3]
    apex = np.broadcast_to(centers[:, None], corners.shape)
    sides = np.stack([apex, corners], 2)  # [N, 4, 2, 3]
    base = np.stack([corners, np.roll(corners, -1, 1)], 2)
    return np.concatenate([sides, base], 1)


def plot_frustums(pred, gt, centers, path, every=5, top_down=False, text=None, scale=None):
    """Estimated vs ground-truth camera pyramids of a scene (Fig. 6).

    pred, gt: `[N, 3, 3]` world-to-camera rotations; centers: `[N, 3]`
    ground-truth camera centres. The estimate is gauge-aligned to the ground
    truth (`pred @ S*`, paper Eq. 9) and both are drawn at the ground-truth
    centres, every `every`-th camera. `top_down` projects onto the x-y plane
    (ScanNet's z is up). text: written in the top-left corner (errors, time).
    """
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    centers = np.asarray(centers, np.float64)
    s = np.asarray(geometry.align_rotations(jnp.asarray(pred, jnp.float32),
                                            jnp.asarray(gt, jnp.float32)), np.float64)
    aligned = pred @ s
    pick = np.arange(0, len(gt), max(1, every))
    if scale is None:
        extent = np.ptp(centers, 0).max() if len(centers) > 1 else 1.0
        scale = 0.05 * max(extent, 1e-3)
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(111) if top_down else fig.add_subplot(111, projection="3d")
    for rot, color, label in ((gt, TRUTH_COLOR, "ground truth"),
                              (aligned, ESTIMATE_COLOR, "estimate")):
        lines = frustum_lines(rot[pick], centers[pick], scale)
        for k, seg in enumerate(lines.reshape(-1, 2, 3)):
            kw = dict(color=color, linewidth=0.6, label=label if k == 0 else None)
            if top_down:
                ax.plot(seg[:, 0], seg[:, 1], **kw)
            else:
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], **kw)
    if top_down:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    else:
        ax.set_box_aspect(np.maximum(np.ptp(centers[pick], 0), scale))  # metric proportions
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    if text:
        fig.text(0.02, 0.98, text, va="top", ha="left", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_corruption_curves(num_outliers, curves, path, metrics=("mean", "median")):
    """Error against the number of appended outlier images (Fig. 7).

    num_outliers: `[K]` ints; curves: variant name -> list of K summary dicts
    (keys as `ErrorAccumulator.summary()`). One panel per metric. Writes `path`.
    """
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 3.5), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        for name, summaries in curves.items():
            ax.plot(num_outliers, [s[metric] for s in summaries], "o-", label=name)
        ax.set_xlabel("number of outlier images")
        ax.set_ylabel(f"{metric} error (deg)")
        ax.set_xticks(list(num_outliers))
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
