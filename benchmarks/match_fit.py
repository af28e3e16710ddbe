"""Rotations fitted to the encoder's own matches, next to the trained head: do a run's
features hold the relative rotations of new frames in a form that plain geometry reads?

    python benchmarks/match_fit.py --workdir runs/real [--stage pretrain] [--split val]
        [--refine_unit blocks_0 --refine_radius 1]

For every pair of every set of each source of the split, the features of one encoder
unit (`--unit`, default `blocks_4`: Lite0's last unit at stride 8, frozen ImageNet
weights in configs/real_cpu.py) are L2-normalised at each position and matched by
mutual nearest neighbour; each match is placed to sub-cell precision by a parabola
through the correlations about its peak. With the prepared index's intrinsics the
matches give three estimates of the pair's rotation `R_ij = R_j R_i^T`:

  head       the trained pair head (pretraining's pair output, one direction).
  refined    the rotation nearest the matches' bearings (weighted Kabsch), reweighted
             from the head's estimate by a Cauchy loss of scale `--scale` (radians on
             the unit sphere; 8 iterations): it ignores the camera's translation.
  essential  cv2.findEssentialMat (RANSAC, 1 px) and cv2.recoverPose on the matches:
             translation included; the head's estimate where it fails or where fewer
             than 8 matches are mutual.
  epipolar   `relative_pose.epipolar_rotation` (JAX, jitted) on the same matches, from
             the refined estimate: a search over the translation's direction.

With `--refine_unit` (blocks_0: stride 2) each mutual match is refined on that unit's
finer features (`match_rotation.refined_matches`) and both fits use the finer matches.

Prints per source the number of pairs and the median and mean geodesic error of each
(and of identity), in degrees, and writes JSON (`--json`). A diagnostic: nothing here
selects a model or a setting.
"""

import argparse
import json
import pathlib
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import geometry, run_dir  # noqa: E402
from earnet_jax.data import sources  # noqa: E402
from earnet_jax.losses import relative_targets  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402
from earnet_jax.models import match_rotation, relative_pose  # noqa: E402
from earnet_jax.view_pairs import pair_indices  # noqa: E402

ESTIMATES = ("identity", "head", "refined", "essential", "epipolar")
MIN_MATCHES = match_rotation.MIN_MATCHES


def pair_matches(model, variables, unit, refine_unit=None, radius=1):
    """Jitted `images [B, N, H, W, 3]` -> (the mutual matches of the unit's L2-normalised
    features, `match_rotation.mutual_matches` (cells `[B P, h w, 2]`, mutual `[B P, h w]`),
    or with a `refine_unit` their refinement on its features,
    `match_rotation.refined_matches` (first cells `[h w r r, 2]`, cells `[B P, h w r r, 2]`,
    mutual and valid `[B P, h w r r]`); the first cells, the map's (h, w); the head's
    relative rotations `[B P, 3, 3]`)."""

    @jax.jit
    def run(images):
        b, n = images.shape[:2]
        _, state = model.apply(variables, images.reshape(b * n, *images.shape[2:]),
                               method=model_lib.EARNet.encode, capture_intermediates=True,
                               mutable=["intermediates"])
        i, j = pair_indices(n)

        def pairs(name):
            f = state["intermediates"]["encoder"][name]["__call__"][0]
            f = (f / jnp.linalg.norm(f, axis=-1, keepdims=True)).reshape(b, n, *f.shape[1:])
            return [f[:, k].reshape(-1, *f.shape[2:]) for k in (i, j)]

        f_i, f_j = pairs(unit)
        m, h, w, _ = f_i.shape
        second, mutual = match_rotation.mutual_matches(
            jnp.einsum("mabc,mdec->mabde", f_i, f_j).reshape(m, h * w, h * w), w)
        first = match_rotation.cell_grid(h, w)
        if refine_unit:
            fine_i, fine_j = pairs(refine_unit)
            first, second, valid = match_rotation.refined_matches(second, fine_i, fine_j,
                                                                  radius)
            mutual = jnp.repeat(mutual, second.shape[1] // (h * w), 1) & valid
            h, w = fine_i.shape[1:3]
        out = model.apply(variables, images, train=False, use_averaging=False)
        return first, second, mutual, (h, w), out.relative_rotations.reshape(-1, 3, 3)

    return run


def pixels(cells, map_hw, image_hw):
    """Cells `[..., 2]` (y, x) of an `map_hw` map -> pixels `[..., 2]` float64 (x, y) of an
    `image_hw` image, centres at integers (`data.intrinsics`)."""
    scale = np.array([image_hw[1] / map_hw[1], image_hw[0] / map_hw[0]])  # per cell, (x, y)
    return np.asarray(cells, np.float64)[..., ::-1] * scale - 0.5


def _bearings(k, pixels):
    """Unit rays `[M, K, 3]` of pixels `[M, K, 2]` through intrinsics `[M, 3, 3]`."""
    rays = np.einsum("mab,mkb->mka", np.linalg.inv(k),
                     np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], -1))
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def refined_rotations(k, first, second, mutual, start, scale, iterations=8):
    """Rotation-only fit to the mutual matches by IRLS (Cauchy, `scale`) from `start`
    (`match_rotation.rotation_refit`)."""
    b1 = _bearings(k, np.broadcast_to(first, second.shape))
    rotations, _ = match_rotation.rotation_refit(b1, _bearings(k, second), mutual, start,
                                                 scale, iterations)
    return np.asarray(rotations, np.float64)


def essential_rotations(k, first, second, mutual, fallback):
    """cv2's five-point RANSAC and pose recovery per pair; `fallback` where it fails."""
    out = fallback.copy()
    for p in range(len(out)):
        keep = mutual[p]
        if keep.sum() < MIN_MATCHES:
            continue
        a, b = first[keep].astype(np.float64), second[p][keep].astype(np.float64)
        try:
            essential, inliers = cv2.findEssentialMat(a, b, k[p], method=cv2.RANSAC,
                                                      prob=0.999, threshold=1.0)
        except cv2.error:  # degenerate sample (solvePoly)
            continue
        if essential is None or essential.shape != (3, 3):
            continue
        _, rotation, _, _ = cv2.recoverPose(essential, a, b, k[p], mask=inliers)
        out[p] = rotation
    return out


@jax.jit
def _epipolar(*pairs):
    """`relative_pose.epipolar_rotation` over the pairs, 4 at a time (memory: 4 T K 3)."""
    return jax.lax.map(lambda a: relative_pose.epipolar_rotation(*a), pairs, batch_size=4)


def epipolar_rotations(k, first, second, mutual, start):
    """`relative_pose.epipolar_rotation` per pair from `start`; `start` where fewer than
    `MIN_MATCHES` matches are mutual."""
    b1 = _bearings(k, np.broadcast_to(first, second.shape))
    rotations, _, _ = _epipolar(*(jnp.asarray(a, jnp.float32) for a in (
        b1, _bearings(k, second), mutual, start, k[:, 0, 0])))
    usable = (mutual.sum(-1) >= MIN_MATCHES)[:, None, None]
    return np.where(usable, np.asarray(rotations, np.float64), start)


def source_errors(config, workdir, run, name, split, scale):
    """`{estimate: geodesic errors [pairs]}` in degrees for one source."""
    intrinsics = np.load(sources.prepared_index(config, workdir, split, name))["intrinsics"]
    if not np.allclose(intrinsics, intrinsics[:, :1]):
        raise ValueError(f"source {name!r}: the images of a set have different intrinsics; "
                         f"the fits take one camera per pair")
    dataset = sources.eval_dataset(config, workdir, config.eval_batch_size, name, split)
    errors, seen = {e: [] for e in ESTIMATES}, 0
    for batch in dataset:
        images = np.asarray(batch["images"])
        b, n = images.shape[:2]
        first, second, mutual, map_hw, head = run(jnp.asarray(images))
        first, second = (pixels(c, map_hw, images.shape[2:4]) for c in (first, second))
        mutual, head = np.asarray(mutual), np.asarray(head, np.float64)
        true = np.asarray(relative_targets(np.asarray(batch["rotations"]))).reshape(-1, 3, 3)
        i, _ = pair_indices(n)
        k = intrinsics[seen:seen + b][:, i].reshape(-1, 3, 3)
        seen += b
        refined = refined_rotations(k, first, second, mutual, head, scale)
        estimates = dict(identity=np.broadcast_to(np.eye(3), head.shape), head=head,
                         refined=refined,
                         essential=essential_rotations(k, first, second, mutual, head),
                         epipolar=epipolar_rotations(k, first, second, mutual, refined))
        for e, rotations in estimates.items():
            errors[e].append(np.asarray(geometry.geodesic_angle(rotations, true)))
    return {e: np.degrees(np.concatenate(v)) for e, v in errors.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=pathlib.Path)
    parser.add_argument("--stage", default="pretrain")
    parser.add_argument("--split", default="val")
    parser.add_argument("--unit", default="blocks_4", help="encoder unit whose output is matched")
    parser.add_argument("--scale", type=float, default=0.02, help="Cauchy scale of the refit")
    parser.add_argument("--refine_unit", default=None,
                        help="a finer unit (blocks_0: stride 2) that refines each match")
    parser.add_argument("--refine_radius", type=int, default=1,
                        help="search radius of the refinement, in fine cells")
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    loaded = run_dir.load_model_and_config(run_dir.model_dir(args.workdir, args.stage))
    config = loaded.run_config
    run = pair_matches(model_lib.build_model(loaded.model_config), loaded.variables,
                            args.unit, args.refine_unit, args.refine_radius)
    rows = []
    for name, _ in sources.data_sources(config, args.workdir, args.split):
        errors = source_errors(config, args.workdir, run, name, args.split, args.scale)
        for e in ESTIMATES:
            rows.append(dict(source=name, estimate=e, pairs=len(errors[e]),
                             median_deg=float(np.median(errors[e])),
                             mean_deg=float(np.mean(errors[e]))))
    refine = f", refined on {args.refine_unit} (radius {args.refine_radius})" * bool(
        args.refine_unit)
    print(f"{args.workdir} ({args.stage}), {args.split} pairs, matches of {args.unit}{refine}; "
          f"geodesic error, degrees")
    print("| source | pairs | " + " | ".join(f"{e} median / mean" for e in ESTIMATES) + " |")
    print("|---|---|" + "---|" * len(ESTIMATES))
    for name in dict.fromkeys(r["source"] for r in rows):
        cells = {r["estimate"]: r for r in rows if r["source"] == name}
        print(f"| {name} | {cells['head']['pairs']} | " + " | ".join(
            f"{cells[e]['median_deg']:.2f} / {cells[e]['mean_deg']:.2f}" for e in ESTIMATES)
              + " |")
    if args.json:
        args.json.write_text(json.dumps(dict(unit=args.unit, refine_unit=args.refine_unit,
                                             refine_radius=args.refine_radius,
                                             scale=args.scale, rows=rows),
                                        indent=1))


if __name__ == "__main__":
    main()
