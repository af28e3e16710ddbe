"""Pair protocol (SuperGlue format) on 7-Scenes pairs: parsing, EXIF turns, metrics, CLI."""

import json
import pathlib
import shutil
import subprocess
import sys

import cv2
import jax
import ml_collections
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import checkpointing
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import pair_protocol
from earnet_jax.evaluation import pairs as pairs_setup
from earnet_jax.models import earnet as model_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
FRAME_PAIRS = ((0, 15), (60, 80), (200, 220), (280, 300), (350, 375), (420, 440))
# (frame pair, rot0, rot1): stored turned back, so that the protocol's turn undoes it.
TURNED = (((60, 80), 1, 3), ((200, 220), 2, 0))
MODEL_SIZE = 32


def _quarter_turn(k, hw):
    """Test's own closed form: K and camera turn of one np.rot90 turn of an (h, w) image
    with K = k: pixel (u, v) -> (v, w - 1 - u), camera (X, Y, Z) -> (Y, -X, Z)."""
    (fx, fy, cx, cy), (_, w) = (k[0, 0], k[1, 1], k[0, 2], k[1, 2]), hw
    turned = np.array([[fy, 0.0, cy], [0.0, fx, w - 1 - cx], [0.0, 0.0, 1.0]])
    return turned, np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])


def _stored_view(image, k, rot):
    """The image, K and camera turn P as a file with EXIF turn `rot` would store them:
    turned by -rot, so that np.rot90(stored, rot) is `image` again."""
    turn = np.eye(3)
    for _ in range((4 - rot) % 4):
        k, p = _quarter_turn(k, image.shape[:2])
        image, turn = np.rot90(image), p @ turn
    return np.ascontiguousarray(image), k, turn


def _line(name0, name1, rot0, rot1, k0, k1, t):
    return " ".join([name0, name1, str(rot0), str(rot1)]
                    + [repr(float(v)) for v in np.concatenate([k0.ravel(), k1.ravel(),
                                                               t.ravel()])])


@pytest.fixture(scope="module")
def pairs_case(seven_scenes_root, tmp_path_factory):
    """A pairs file over 7-Scenes frames: 6 plain pairs, 2 turned copies, a missing image
    and a NaN pose. Returns (pairs_file, root, gt R_01 of the scored pairs in order)."""
    root = tmp_path_factory.mktemp("pairs")
    seq = seven_scenes_root / "seq-01"
    k = np.loadtxt(seven_scenes_root / "camera-intrinsics.txt")

    def pose(i):
        return np.loadtxt(seq / f"frame-{i:06d}.pose.txt")  # camera-to-world

    def name(i):
        return f"seq-01/frame-{i:06d}.color.jpg"

    (root / "seq-01").mkdir()
    for pair in FRAME_PAIRS:
        for i in pair:
            shutil.copy(seq / f"frame-{i:06d}.color.jpg", root / name(i))
    lines, gts = ["# name0 name1 rot0 rot1 K0 K1 T_0to1", ""], []
    for a, b in FRAME_PAIRS:
        t = np.linalg.inv(pose(b)) @ pose(a)  # camera a -> world -> camera b
        lines.append(_line(name(a), name(b), 0, 0, k, k, t))
        gts.append(t[:3, :3])
    for (a, b), rot0, rot1 in TURNED:
        t = np.linalg.inv(pose(b)) @ pose(a)
        views = []
        for i, rot in ((a, rot0), (b, rot1)):
            image = cv2.imread(str(seq / f"frame-{i:06d}.color.jpg"))
            stored, k_stored, turn = _stored_view(image, k, rot)
            path = f"turned/{i}_{rot}.png"  # lossless: the protocol recovers the same pixels
            (root / "turned").mkdir(exist_ok=True)
            cv2.imwrite(str(root / path), stored)
            views.append((path, k_stored, turn))
        t_stored = np.eye(4)
        t_stored[:3, :3] = views[1][2] @ t[:3, :3] @ views[0][2].T
        t_stored[:3, 3] = views[1][2] @ t[:3, 3]
        lines.append(_line(views[0][0], views[1][0], rot0, rot1, views[0][1], views[1][1],
                           t_stored))
        gts.append(t[:3, :3])
    a, b = FRAME_PAIRS[0]
    t = np.linalg.inv(pose(b)) @ pose(a)
    lines.append(_line("seq-01/missing.jpg", name(b), 0, 0, k, k, t))
    lines.append(_line(name(a), name(b), 0, 0, k, k, np.full((4, 4), np.nan)))
    pairs_file = root / "pairs.txt"
    pairs_file.write_text("\n".join(lines) + "\n")
    return pairs_file, root, np.stack(gts)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random-init tiny model whose config, like one written before models recorded
    their input size, has it only as data.image_size: the predictor must not fall
    back to the default size (its parameters would not fit)."""
    directory = tmp_path_factory.mktemp("model") / "model"
    model_config = model_lib.default_model_config()
    model_config.update(widths=(8, 8, 16), pfa_width=16, rotation_hidden=32,
                        confidence_hidden=(16, 8), num_bins=36)
    model_config = ml_collections.ConfigDict(
        {k: v for k, v in model_config.to_dict().items()
         if k not in ("image_size", "keep_aspect_ratio")})
    config = ml_collections.ConfigDict(dict(model=model_config.to_dict(),
                                            data=dict(image_size=MODEL_SIZE)))
    # rbg keys: threefry initialisers cost ~1 s of XLA CPU compile each.
    variables = model_lib.init_variables(model_lib.build_model(model_config),
                                         jax.random.key(0, impl="rbg"), 2,
                                         (MODEL_SIZE, MODEL_SIZE))
    checkpointing.export_variables(directory, dict(variables), config, 0)
    return directory


def test_rotate_view_matches_np_rot90():
    """A 3D point's pixel, marked in an image and turned by np.rot90, lands where K' P X
    projects, for every turn (non-square image, fx != fy, off-centre principal point)."""
    k = np.array([[500.0, 0, 130.0], [0, 450.0, 70.0], [0, 0, 1]])
    h, w = 120, 200
    for u, v in ((17, 33), (150, 100), (0, 119)):
        x = np.linalg.inv(k) @ np.array([u, v, 1.0]) * 2.5
        image = np.zeros((h, w), np.uint8)
        image[v, u] = 1
        for rot in range(4):
            (v_rot, u_rot), = np.argwhere(np.rot90(image, rot))
            k_rot, turn = pair_protocol.rotate_view(k, (h, w), rot)
            p = k_rot @ turn @ x
            np.testing.assert_allclose(p[:2] / p[2], [u_rot, v_rot], atol=1e-9)
            np.testing.assert_allclose(turn @ turn.T, np.eye(3), atol=1e-12)


def test_pose_auc_matches_brute_force():
    errors = np.array([0.3, 1.7, 4.2, 4.9, 7.5, 12.0, 19.0, 33.0, np.inf, np.inf])
    for t, auc in zip((5, 10, 20), pair_protocol.pose_auc(errors, (5, 10, 20)), strict=True):
        assert auc == pytest.approx(_brute_force_auc(errors, t), abs=1e-6)
    assert pair_protocol.pose_auc([np.inf, np.inf], (5,)) == [0.0]
    assert pair_protocol.pose_auc([0.0, 0.0], (5,)) == [1.0]


def _brute_force_auc(errors, t):
    """SuperGlue's recall curve (linear through (0, 0) and (e_k, k / n) for e_k < t, then
    flat up to t) sampled on a fine grid."""
    below = np.sort(errors[errors < t])
    grid = np.linspace(0.0, t, 200_001)
    recall = np.interp(grid, np.r_[0.0, below], np.arange(len(below) + 1) / len(errors))
    return np.trapezoid(recall, grid) / t


def test_malformed_line_names_its_number(tmp_path):
    k, t = np.eye(3), np.eye(4)
    good = _line("a.png", "b.png", 0, 0, k, k, t)
    path = tmp_path / "pairs.txt"
    path.write_text(good + "\n\n" + good.rsplit(" ", 1)[0] + "\n")
    with pytest.raises(ValueError, match="line 3: expected 38 fields"):
        pair_protocol.read_pairs(path)
    path.write_text(good.replace(" 0 0 ", " 0 x ", 1) + "\n")
    with pytest.raises(ValueError, match="line 1"):
        pair_protocol.read_pairs(path)
    path.write_text(good.replace(" 0 0 ", " 0 4 ", 1) + "\n")
    with pytest.raises(ValueError, match="line 1: rot0 / rot1"):
        pair_protocol.read_pairs(path)


def test_pairs_setup_cli(pairs_case, checkpoint, tmp_path):
    pairs_file, root, gts = pairs_case
    out = tmp_path / "eval"
    cmd = [sys.executable, str(REPO / "evaluate.py"), "--checkpoint", str(checkpoint),
           "--setup", "pairs", f"--config.evals.pairs_file={pairs_file}",
           f"--config.evals.pairs_root={root}", "--config.evals.classical_features=1000",
           "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| identity |" in proc.stdout and "AUC@20 (%)" in proc.stdout
    written = json.loads((out / "pairs" / "results.json").read_text())
    assert (out / "pairs" / "results.md").read_text().strip() in proc.stdout

    nt = len(FRAME_PAIRS) + len(TURNED)
    assert (written["num_pairs"], written["num_scored"], written["num_skipped"]) == (nt + 2, nt, 2)
    skipped = {s["line"]: s["reason"] for s in written["skipped"]}
    assert set(skipped) == {nt + 3, nt + 4}  # after the comment and the blank line
    assert "missing image" in skipped[nt + 3] and "non-finite" in skipped[nt + 4]

    rows, records = written["rows"], written["pairs"]
    names = (pairs_setup.PAIR_MODEL_NAME, pairs_setup.PAIR_CLASSICAL_NAME, evaluation.IDENTITY_NAME)
    assert list(rows) == list(names)
    assert all(rows[n]["nt"] == nt for n in names)
    errors = {n: np.array([np.inf if r["errors_deg"][n] is None else r["errors_deg"][n]
                           for r in records]) for n in names}

    # Identity: the error is the ground-truth relative angle (scipy projects the blocks).
    angles = np.degrees(Rotation.from_matrix(gts).magnitude())
    np.testing.assert_allclose(errors["identity"], angles, atol=1e-3)
    np.testing.assert_allclose([r["gt_angle_deg"] for r in records], angles, atol=1e-3)
    assert rows["identity"]["ns"] == nt
    assert rows["identity"]["mean"] == pytest.approx(angles.mean(), abs=1e-3)
    assert rows["identity"]["median"] == pytest.approx(np.median(angles), abs=1e-3)

    # The turned copies are the same pairs: every method gives the same error.
    for k, ((a, b), _, _) in enumerate(TURNED):
        twin = FRAME_PAIRS.index((a, b))
        for n in names:
            assert errors[n][len(FRAME_PAIRS) + k] == pytest.approx(errors[n][twin], abs=1e-3)

    sift = rows[pairs_setup.PAIR_CLASSICAL_NAME]
    assert sift["median"] < 3.0  # slow-motion frames: SIFT is accurate
    for n in names:
        for t in (5, 10, 20):
            assert rows[n][f"auc{t}"] == pytest.approx(_brute_force_auc(errors[n], t), abs=1e-6)
            assert rows[n][f"acc{t}"] == pytest.approx(np.mean(errors[n] < t))
    model = rows[pairs_setup.PAIR_MODEL_NAME]
    assert np.all(np.isfinite(errors[pairs_setup.PAIR_MODEL_NAME]))
    assert model["ns"] == nt and 0 <= model["mean"] <= 180 and model["time_s"] > 0


def test_method_failing_every_pair_is_dashed_not_nan():
    """A method with no successful pair has no mean or median: the pairs table writes "-"
    there (as the other tables do), never "nan", and results.json gets null."""
    result = pair_protocol.PairResults(
        errors={"EAR-Net": np.array([np.inf, np.inf]), "Identity": np.array([3.0, 12.0])},
        seconds={"EAR-Net": np.array([0.5, 0.25]), "Identity": np.array([0.0, 0.0])},
        records=[dict(line=1), dict(line=2)], skipped=[])
    rows = result.summaries()
    assert rows["EAR-Net"]["mean"] is None and rows["EAR-Net"]["median"] is None
    md = pairs_setup.markdown("pairs.txt", result)
    assert "nan" not in md.lower()
    lines = md.splitlines()
    # Columns: Mn, Med, Acc@5/10/20, AUC@5/10/20 (%), NS/NT, t (s); failures never count.
    assert "| EAR-Net | - | - | 0.00 | 0.00 | 0.00 | 0.00 | 0.00 | 0.00 | 0/2 | 0.3750 |" in lines
    # Identity: errors 3 and 12 deg; AUC@5 = area under (0,0)-(3,1/2)-(5,1/2), over 5.
    auc5, auc10 = (0.75 + 1.0) / 5, (0.75 + 3.5) / 10
    auc20 = (0.75 + 9 * 0.75 + 8 * 1.0) / 20  # up to (12, 1), then flat
    assert (f"| Identity | 7.50 | 7.50 | 50.00 | 50.00 | 100.00 | {100 * auc5:.2f} | "
            f"{100 * auc10:.2f} | {100 * auc20:.2f} | 2/2 | 0.0000 |") in lines
    assert json.loads(json.dumps(rows))["EAR-Net"]["mean"] is None
    # No pairs at all: every averaged value is "-".
    empty = pair_protocol.summarize(np.array([]))
    assert all(empty[k] is None for k in ("mean", "median", "acc10", "auc10"))


def test_wide_pairs_file_holds_the_poses_wide_pairs(seven_scenes_root, tmp_path):
    """`wide_pairs` writes pairs of test frames whose relative rotation, read back by the
    pair protocol, is the pose files' `R_1 R_0^T` (read here with numpy) and lies in the
    angle range; names resolve under the root; K is the camera's."""
    from earnet_jax.evaluation import wide_pairs

    out = tmp_path / "wide.txt"
    count = wide_pairs.wide_pairs("7scenes", seven_scenes_root, "all", out, num_pairs=12,
                                  angle_range=(20.0, 45.0), frame_range=(400, 500))
    pairs = pair_protocol.read_pairs(out)
    assert count == len(pairs) >= 5
    assert len({(p.name0, p.name1) for p in pairs}) == len(pairs)
    k = np.loadtxt(seven_scenes_root / "camera-intrinsics.txt")
    for pair in pairs:
        t_wc0, t_wc1 = (np.loadtxt(seven_scenes_root / name.replace(".color.jpg", ".pose.txt"))
                        for name in (pair.name0, pair.name1))
        for t in (t_wc0, t_wc1):  # the files' blocks are near-orthonormal; Frame projects
            t[:3, :3] = pair_protocol.project_to_rotation(t[:3, :3])
        truth = t_wc1[:3, :3].T @ t_wc0[:3, :3]
        np.testing.assert_allclose(pair.t_0to1[:3, :3], truth, atol=1e-6)
        np.testing.assert_allclose(pair.t_0to1, np.linalg.inv(t_wc1) @ t_wc0, atol=1e-6)
        angle = np.degrees(Rotation.from_matrix(
            pair_protocol.project_to_rotation(truth)).magnitude())
        assert 20.0 <= angle <= 45.0
        assert (pair.rot0, pair.rot1) == (0, 0)
        np.testing.assert_allclose(pair.k0, k, rtol=1e-6)
        images, _, _ = pair_protocol.load_pair(pair, seven_scenes_root)
        assert images[0].shape == (480, 640, 3)


def _pose_rotations(image_paths):
    """Camera-to-world rotations `[N, 3, 3]` (scipy `Rotation`) of 7-Scenes images, read
    from their pose files with numpy; scipy projects the not quite orthonormal blocks."""
    return Rotation.from_matrix(np.stack([
        np.loadtxt(str(p).replace(".color.jpg", ".pose.txt").replace(".color.png", ".pose.txt"))
        [:3, :3] for p in image_paths]))


def test_wide_sets_lie_in_the_angle_range(seven_scenes_root, tmp_path):
    """`wide_sets` writes 7-image sets whose angles, from the pose files (numpy, scipy),
    lie in range by their rule: each image's to the set's first under "reference", every
    pair's under "pairs"; no set in range, a missing root or an empty range is an error."""
    from earnet_jax.data import make_sets
    from earnet_jax.evaluation import wide_pairs

    frames = dict(frame_range=(440, 500), frame_step=2)  # 30 frames: ~1 s a call
    out = tmp_path / "reference.npz"
    count = wide_pairs.wide_sets("7scenes", seven_scenes_root, "all", out, num_sets=6,
                                 angle_range=(20.0, 45.0), rule="reference", **frames)
    index = make_sets.load_index(out)
    assert count == len(index["scan"]) == 6 and index["meta"]["sampling"] == "reference"
    assert index["image_paths"].shape == (6, 7)
    assert len({frozenset(ids) for ids in index["frame_ids"].tolist()}) == 6
    for paths, ids, rotations in zip(index["image_paths"], index["frame_ids"],
                                     index["rotations"], strict=True):
        assert len(set(ids)) == 7 and all(440 <= i < 500 and i % 2 == 0 for i in ids)
        cam_to_world = _pose_rotations(paths)
        np.testing.assert_allclose(rotations, cam_to_world.inv().as_matrix(), atol=1e-5)
        angles = np.degrees((cam_to_world[1:].inv() * cam_to_world[0]).magnitude())
        assert np.all((angles >= 20.0 - 1e-3) & (angles <= 45.0 + 1e-3)), angles

    # Every pair: none at 20-45 deg along this path (nothing written), but some at 3-30.
    with pytest.raises(ValueError, match=r"no 7-image set of rule 'pairs' .* 30 frames read"):
        wide_pairs.wide_sets("7scenes", seven_scenes_root, "all", tmp_path / "none.npz",
                             num_sets=6, angle_range=(20.0, 45.0), rule="pairs", **frames)
    assert not (tmp_path / "none.npz").exists()
    out = tmp_path / "pairs.npz"
    assert wide_pairs.wide_sets("7scenes", seven_scenes_root, "all", out, num_sets=4,
                                angle_range=(3.0, 30.0), rule="pairs", **frames) == 4
    i, j = np.triu_indices(7, 1)
    for paths in make_sets.load_index(out)["image_paths"]:
        cam_to_world = _pose_rotations(paths)
        angles = np.degrees((cam_to_world[j].inv() * cam_to_world[i]).magnitude())
        assert np.all((angles >= 3.0 - 1e-3) & (angles <= 30.0 + 1e-3)), angles

    for root, frame_range, message in ((tmp_path / "missing", (440, 500), "not a folder"),
                                       (seven_scenes_root, (500, 440), "holds no frame"),
                                       (seven_scenes_root, (9000, 9100), "0 frames read")):
        with pytest.raises(ValueError, match=message):
            wide_pairs.wide_sets("7scenes", root, "all", tmp_path / "bad.npz", num_sets=2,
                                 angle_range=(20.0, 45.0), rule="reference",
                                 frame_range=frame_range)


def test_fit_size_reads_a_sets_index_of_ones_own(seven_scenes_root, tmp_path, capsys):
    """`benchmarks/fit_size.py --sets NAME=FILE` finds an index's frames by its meta and
    loads its sets as it loads a run's (images at the files' size, each image's K, the
    index's rotations); a malformed entry, a missing file or root or an empty index is a
    usage error before any model is read. (Scoring is the run's splits' code.)"""
    import runpy

    from earnet_jax.data import make_sets
    from earnet_jax.evaluation import wide_pairs

    fit_size = runpy.run_path(str(REPO / "benchmarks" / "fit_size.py"))
    index_file = tmp_path / "wide.npz"
    wide_pairs.wide_sets("7scenes", seven_scenes_root, "all", index_file, num_sets=2,
                         angle_range=(20.0, 45.0), rule="reference", frame_range=(440, 500),
                         frame_step=2)
    (name, path, source), = fit_size["index_sources"]([f"wide={index_file}"])
    assert (name, path) == ("wide", str(index_file))
    assert source == dict(dataset="7scenes", root=str(seven_scenes_root.resolve()),
                          split="all", frame_range=(440, 500))
    images, ks, rotations, index, _ = fit_size["load_sets"](path, source, max_sets=-1)
    assert images.shape == (2, 7, 480, 640, 3) and images.dtype == np.uint8
    np.testing.assert_allclose(ks, np.broadcast_to(
        np.loadtxt(seven_scenes_root / "camera-intrinsics.txt"), (2, 7, 3, 3)))
    np.testing.assert_array_equal(rotations, make_sets.load_index(index_file)["rotations"])
    first = cv2.cvtColor(cv2.imread(str(index["image_paths"][1, 3])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(images[1, 3], first)

    for stem, root in (("empty", seven_scenes_root), ("rootless", tmp_path / "missing")):
        with open(tmp_path / f"{stem}.npz", "wb") as f:
            np.savez(f, rotations=np.zeros((0, 7, 3, 3)), meta=np.array(json.dumps(dict(
                dataset="7scenes", root=str(root), split="all", frame_range=None))))
    for entry, message in (("wide", "takes NAME=FILE"), ("a=/no/such.npz", "no sets index"),
                           (f"a={tmp_path / 'empty.npz'}", "holds no set"),
                           (f"a={tmp_path / 'rootless.npz'}", "is not a folder"),
                           (f"a={index_file} a={index_file}", "given twice")):
        with pytest.raises(SystemExit):
            fit_size["main"](["fit_size.py", "--workdir", str(tmp_path / "no_run"),
                              *(f"--sets={e}" for e in entry.split(" "))])
        assert message in capsys.readouterr().err
