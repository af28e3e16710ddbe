"""Image-set sampling by overlap or by viewing angle, view graphs, corrupted sets.

The paper's appendix on sampling is not part of our copy of the paper; the
rule used here is the one of DESIGN.md: every pair of a set has overlap in
`[lo, hi]`. Datasets without depth (DTU) are sampled by viewing angle
instead: every pair's relative rotation angle in `[lo, hi]` degrees. The
angle of pair (i, j) is the geodesic angle of `R_ij = R_j R_i^T` (the
rotation the network predicts; roll counts, unlike the angle between
optical axes). Both rules only decide which pairs are compatible; one greedy
grower (`grow_sets`) draws the sets: a random start frame, then a random
frame compatible with all chosen ones; duplicates are rejected.
"""

import numpy as np

from earnet_jax.data import overlap as overlap_lib


def pairs_in_range(values, value_range):
    """`[F, F]` bool: pairs whose value lies in the closed `value_range`, diagonal False."""
    lo, hi = value_range
    ok = (values >= lo) & (values <= hi)
    np.fill_diagonal(ok, False)
    return ok


def relative_angles(rotations):
    """Geodesic angle of `R_ij = R_j R_i^T` between all pairs, degrees.

    rotations: `[F, 3, 3]` world-to-camera. Returns `[F, F]` float64 in
    [0, 180]. `tr(R_j R_i^T)` is the dot product of the flattened matrices, so
    memory is O(F^2), not O(9 F^2).
    """
    flat = np.asarray(rotations, np.float64).reshape(-1, 9)
    cos = (flat @ flat.T - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def grow_sets(compatible, num_sets, set_size, rng=None, max_attempts=None):
    """Draws up to `num_sets` distinct sets in which every pair is compatible.

    compatible: `[F, F]` symmetric bool (diagonal ignored). Returns int
    `[S, set_size]` frame indices (each row sorted), S <= num_sets when too
    few sets exist or were found. max_attempts: greedy tries (default 50 per
    requested set).
    """
    rng = np.random.default_rng(rng)
    ok = np.array(compatible, bool)
    np.fill_diagonal(ok, False)
    starts = np.flatnonzero(ok.sum(1) >= set_size - 1)
    found, seen = [], set()
    if len(starts) == 0:
        return np.zeros((0, set_size), np.int64)
    for _ in range(max_attempts or 50 * num_sets):
        chosen = [rng.choice(starts)]
        cand = ok[chosen[0]].copy()
        while len(chosen) < set_size:
            options = np.flatnonzero(cand)
            if len(options) == 0:
                break
            nxt = rng.choice(options)
            chosen.append(nxt)
            cand &= ok[nxt]
        key = tuple(sorted(int(c) for c in chosen))
        if len(key) == set_size and key not in seen:
            seen.add(key)
            found.append(key)
            if len(found) == num_sets:
                break
    return np.array(found, np.int64).reshape(-1, set_size)


def sample_sets(overlap, num_sets, set_size=7, overlap_range=(0.4, 0.8), rng=None,
                max_attempts=None):
    """Sets whose pairwise overlaps are in range. overlap: `[F, F]` symmetric.
    Returns int `[S, set_size]` (`grow_sets`)."""
    return grow_sets(pairs_in_range(overlap, overlap_range), num_sets, set_size, rng,
                     max_attempts)


def sample_sets_by_angle(rotations, num_sets, set_size, angle_range_deg, rng=None,
                         max_attempts=None, allowed=None):
    """Sets whose pairwise relative rotation angles (`relative_angles`) are in range.

    rotations: `[F, 3, 3]` world-to-camera. allowed: optional `[F, F]` bool that
    a pair must satisfy as well (e.g. a lower overlap bound where there is
    depth). Returns int `[S, set_size]` (`grow_sets`).
    """
    ok = pairs_in_range(relative_angles(rotations), angle_range_deg)
    if allowed is not None:
        ok &= allowed
    return grow_sets(ok, num_sets, set_size, rng, max_attempts)


def sample_sets_by_reference(rotations, num_sets, set_size, angle_range_deg, rng=None,
                             max_attempts=None, allowed=None):
    """Sets of a reference frame and `set_size - 1` others whose rotation angles to it
    (`relative_angles`) are in range; the others' angles to each other are free.

    rotations: `[F, 3, 3]` world-to-camera; allowed: optional `[F, F]` bool that each
    (reference, other) pair must satisfy as well. Returns int `[S, set_size]`: column 0
    the reference, then the others ascending; S < num_sets where fewer distinct sets (as
    frame sets, whatever their reference) were drawn in `max_attempts` (default 50 per
    set) random draws of a reference and its others.
    """
    rng = rng if rng is not None else np.random.default_rng()
    ok = pairs_in_range(relative_angles(rotations), angle_range_deg)
    if allowed is not None:
        ok &= allowed
    np.fill_diagonal(ok, False)
    references = np.flatnonzero(ok.sum(1) >= set_size - 1)
    found, seen = [], set()
    for _ in range((max_attempts or 50 * num_sets) if len(references) else 0):
        reference = int(rng.choice(references))
        others = np.sort(rng.choice(np.flatnonzero(ok[reference]), set_size - 1, replace=False))
        frames = (reference, *map(int, others))
        if frozenset(frames) not in seen:
            seen.add(frozenset(frames))
            found.append(frames)
            if len(found) == num_sets:
                break
    return np.array(found, np.int64).reshape(-1, set_size)


def view_graph(clouds, *, temporal_window=3, neighbours=10, candidates=40, min_overlap=0.1,
               rel_tol=0.1, max_angle_deg=90.0, chunk=1024):
    """Sparse view graph of a whole scan for large-scale inference.

    Edges: every frame to its next `temporal_window` frames, plus for each
    frame its `neighbours` best-overlapping frames (overlap >= min_overlap)
    among the `candidates` nearest by pose distance (camera-centre distance
    in metres + angle between optical axes in radians; axes further apart
    than `max_angle_deg` are excluded). Memory is O(F * chunk), so scans of
    thousands of frames work. Returns int64 `[E, 2]`, i < j, unique, sorted.
    """
    f = clouds.num_frames
    idx = np.arange(f)
    edges = [np.stack([idx[:-d], idx[d:]], -1) for d in range(1, min(temporal_window, f - 1) + 1)]
    centres = -np.einsum("fji,fj->fi", clouds.rot_cw, clouds.t_cw)  # [F, 3]
    axes = clouds.rot_cw[:, 2, :]
    cand = min(candidates, f - 1)
    for s in range(0, f if cand > 0 else 0, chunk):
        rows = idx[s:s + chunk]
        dist = np.linalg.norm(centres[rows, None] - centres[None], axis=-1)
        cos = np.clip(axes[rows] @ axes.T, -1, 1)
        score = dist + np.arccos(cos)
        score[cos < np.cos(np.radians(max_angle_deg))] = np.inf
        score[np.abs(rows[:, None] - idx[None]) <= temporal_window] = np.inf
        near = np.argpartition(score, cand - 1, axis=1)[:, :cand]  # [R, C]
        finite = np.isfinite(np.take_along_axis(score, near, 1))
        i = np.repeat(rows[:, None], cand, 1)[finite]
        j = near[finite]
        o = overlap_lib.pair_overlap(clouds, i, j, rel_tol)
        dense = np.full((len(rows), cand), -1.0, np.float32)
        dense[finite] = o
        top = np.argsort(-dense, 1)[:, :neighbours]
        keep = np.take_along_axis(dense, top, 1) >= min_overlap
        edges.append(np.stack([np.repeat(rows[:, None], top.shape[1], 1)[keep],
                               np.take_along_axis(near, top, 1)[keep]], -1))
    e = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    e = np.sort(e, 1)
    return np.unique(e, axis=0).astype(np.int64)


def outlier_frames(rng, scan_sizes, own_scan, count):
    """`count` random (scan, frame) picks from scans other than `own_scan`.

    Different scans show different scenes, so these images have no overlap
    with the set (the paper's corrupted sets). scan_sizes: frames per scan.
    Returns int `[count, 2]`.
    """
    others = np.array([s for s in range(len(scan_sizes)) if s != own_scan and scan_sizes[s]])
    if count and len(others) == 0:
        raise ValueError("corrupted sets need at least two scans")
    picks = rng.choice(others, count) if count else np.zeros(0, np.int64)
    return np.array([[s, rng.integers(scan_sizes[s])] for s in picks], np.int64).reshape(-1, 2)
