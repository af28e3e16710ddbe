"""Photo textures of the synthetic rooms (`data/textures.py`, `textures="photos"`): same
geometry, poses and depth as procedural textures, upright and seamless crops, only training
frames, clear errors, and image statistics closer to real photographs."""

import json
import pathlib
import runpy

import cv2
import ml_collections
import numpy as np
import pytest
import scipy.stats

from earnet_jax.data import sources, synthetic, textures

TINY = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"


def _write_frames(root, ids, image=None, seq="seq-01"):
    """A 7-Scenes-layout folder whose colour frames are `image` (default: random)."""
    seq_dir = pathlib.Path(root) / seq
    seq_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in ids:
        im = image if image is not None else rng.integers(0, 256, (48, 64, 3), np.uint8)
        cv2.imwrite(str(seq_dir / f"frame-{k:06d}.color.png"), im)
        np.savetxt(seq_dir / f"frame-{k:06d}.pose.txt", np.eye(4))
    return pathlib.Path(root)


def _files(root, pattern):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.glob(pattern))}


def test_photo_textures_change_colours_only(tmp_path):
    kw = dict(num_scans=2, num_frames=3, size=(48, 36), seed=4, num_workers=1)
    proc = synthetic.generate_dataset(tmp_path / "proc", **kw)
    photo = synthetic.generate_dataset(tmp_path / "photo", textures="photos", **kw)
    for pattern in ("scans/*/depth/*.png", "scans/*/pose/*.txt", "scans/*/intrinsic/*.txt",
                    "*.txt"):
        assert _files(proc, pattern) == _files(photo, pattern), pattern
    for scan in ("scene0000_00", "scene0001_00"):
        a, b = (json.loads((r / "scans" / scan / "scene.json").read_text()) for r in (proc, photo))
        assert (a["size"], a["boxes"]) == (b["size"], b["boxes"])
        assert (a["textures"], b["textures"]) == ("procedural", "photos")
        assert len(b["texture_sources"]) == 6 + len(b["boxes"])
    colours = [_files(r, "scans/*/color/*.jpg") for r in (proc, photo)]
    assert colours[0].keys() == colours[1].keys()
    assert all(colours[0][k] != colours[1][k] for k in colours[0])


def test_photo_rendering_is_deterministic(tmp_path):
    kw = dict(num_scans=1, num_frames=2, size=(32, 24), num_workers=1, textures="photos")
    a, b = (synthetic.generate_dataset(tmp_path / n, seed=5, **kw) for n in "ab")
    c = synthetic.generate_dataset(tmp_path / "c", seed=6, **kw)
    assert _files(a, "scans/*/color/*.jpg") == _files(b, "scans/*/color/*.jpg")
    assert _files(a, "scans/*/color/*.jpg") != _files(c, "scans/*/color/*.jpg")


def test_photo_stands_upright_on_a_wall(tmp_path, monkeypatch):
    """A photo bright at its bottom, on every face of an empty room: seen level from the
    room centre at the height of half a texture period, the wall is bright below."""
    monkeypatch.setattr(textures, "CROP_FRACTION", (1.0, 1.0))  # the whole photo
    ramp = np.repeat(np.linspace(0, 255, 200)[:, None], 200, 1).astype(np.uint8)
    root = _write_frames(tmp_path / "ramp", [0], np.repeat(ramp[..., None], 3, 2))
    bank = textures.PhotoBank(((str(root / "seq-01/frame-000000.color.png"),),))
    texture, source = textures.photo_texture(np.random.default_rng(0), bank,
                                             synthetic.TEXTURE_SIZE)
    size = np.array([3.0, 3.0, 3.0])
    room = synthetic.Room(size, np.zeros((0, 2, 3)), texture[None], np.zeros(6, int),
                          light=size / 2)
    pose = np.eye(4)
    pose[:3, :3] = synthetic._look_rotation(np.zeros(1), np.zeros(1), np.zeros(1))[0]
    # One texture period spans TEXTURE_SIZE texels; at half of it the view (+-0.6 m at
    # 1.5 m) stays inside one period.
    pose[:3, 3] = [1.5, 1.5, synthetic.TEXTURE_SIZE * synthetic.TEXEL_METRES / 2]
    colour, _, face = synthetic.render(room, pose, synthetic.default_intrinsics(64, 48), 64, 48)
    assert np.all(face == 1)  # the x-max wall fills the view
    grey = colour.mean(-1)
    assert grey[-12:].mean() > grey[:12].mean() + 60, source


def test_photo_textures_tile_without_seams():
    """Across the wrap-around seam, neighbouring texels differ as little as interior ones."""
    bank = textures.photo_bank()
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(6):
        tex, _ = textures.photo_texture(rng, bank, synthetic.TEXTURE_SIZE)
        tex = tex.astype(np.float32)
        for t in (tex, tex.transpose(1, 0, 2)):
            seam = np.abs(t[:, 0] - t[:, -1]).mean()
            interior = np.abs(np.diff(t, axis=1)).mean()
            ratios.append(seam / interior)
    # Without the cross-fade the seam ratio is 4 to 18 on these crops.
    assert np.mean(ratios) < 1.5 and max(ratios) < 3.0, ratios


def test_texture_frames_come_from_their_range(tmp_path):
    root = _write_frames(tmp_path / "real", range(10))
    out = synthetic.generate_dataset(tmp_path / "syn", num_scans=3, num_frames=1, size=(16, 12),
                                     seed=0, num_workers=1, textures="photos",
                                     texture_frames=[(str(root), (2, 6))])
    used = [s["photo"] for scan in sorted((out / "scans").iterdir())
            for s in json.loads((scan / "scene.json").read_text())["texture_sources"]]
    frames = {p for p in used if not p.startswith(textures.SKIMAGE_PREFIX)}
    assert frames and len(frames) < len(used)  # both groups drawn
    assert {int(pathlib.Path(p).name[6:12]) for p in frames} <= {2, 3, 4, 5}


def test_bad_texture_input_is_a_clear_error(tmp_path):
    root = _write_frames(tmp_path / "real", range(5))
    kw = dict(num_scans=1, num_frames=1, size=(16, 12), num_workers=1)
    with pytest.raises(ValueError, match="textures must be one of"):
        synthetic.generate_dataset(tmp_path / "a", textures="photo", **kw)
    with pytest.raises(ValueError, match="set textures='photos'"):
        synthetic.generate_dataset(tmp_path / "b", texture_frames=[(str(root), (0, 5))], **kw)
    with pytest.raises(FileNotFoundError, match="no seq-\\* folders under"):
        synthetic.generate_dataset(tmp_path / "c", textures="photos",
                                   texture_frames=[(str(tmp_path / "missing"), (0, 5))], **kw)
    with pytest.raises(ValueError, match=r"no frame with id in \[7, 9\).*ids there: 0..4"):
        synthetic.generate_dataset(tmp_path / "d", textures="photos",
                                   texture_frames=[(str(root), (7, 9))], **kw)
    for bad in [(str(root), None), (str(root), (5, 2)), (str(root),), ("", (0, 1))]:
        with pytest.raises(ValueError, match="texture_frames"):
            textures.parse_frame_ranges([bad])
    with pytest.raises(FileNotFoundError, match="cannot read texture photo"):
        textures.load_photo(str(tmp_path / "none.png"))


def _config(root, texture_frames, train_range=(0, 6), split="all"):
    """configs/tiny_test.py with photo textures and a real train / test source."""
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.synthetic.update(num_scans=1, num_frames=1, render_size=(16, 12),
                                 textures="photos", texture_frames=texture_frames)
    config.data.train_sources = ml_collections.ConfigDict(dict(
        real=dict(dataset="7scenes", root=str(root), split=split, frame_range=train_range),
        synthetic=dict(dataset="synthetic")))
    config.data.test_sources = ml_collections.ConfigDict(dict(
        real=dict(dataset="7scenes", root=str(root), split="all", frame_range=(6, 10))))
    return config


def test_config_texture_frames_must_be_training_frames(tmp_path):
    root = _write_frames(tmp_path / "real", range(10))
    # A train range (root spelled differently) renders.
    out = tmp_path / "ok"
    sources._render_synthetic(_config(root, ((f"{root}/../real", (1, 6)),)), tmp_path, out)
    assert (out / "scannetv2_test.txt").is_file()
    bad = {((str(root), (4, 8)),): "is not inside",  # runs into the test range
           ((str(root), (0, 12)),): "is not inside"}
    for frames, message in bad.items():
        with pytest.raises(ValueError, match=message):
            sources._render_synthetic(_config(root, frames), tmp_path, tmp_path / "bad")
    # A train range that meets a held-out source's.
    with pytest.raises(ValueError, match=r"shares frames with the held-out source range \(6, 10\)"):
        sources._render_synthetic(_config(root, ((str(root), (5, 8)),), train_range=(0, 10)),
                                  tmp_path, tmp_path / "bad")
    # Validation frames are held out too.
    config = _config(root, ((str(root), (1, 6)),))
    config.data.val_sources = ml_collections.ConfigDict(dict(
        real=dict(dataset="7scenes", root=str(root), split="all", frame_range=(4, 6))))
    with pytest.raises(ValueError, match=r"held-out source range \(4, 6\)"):
        sources._render_synthetic(config, tmp_path, tmp_path / "bad")
    # A "train" split picks sequences a frame range does not see.
    with pytest.raises(ValueError, match="split 'all'"):
        sources._render_synthetic(_config(root, ((str(root), (0, 6)),), split="train"),
                                  tmp_path, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def _log_gradients(image):
    """log10(1 + |Sobel gradient| / 8) of every pixel of a BGR image `[H, W, 3]`."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    magnitude = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    return np.log10(1 + magnitude / 8).ravel()


def test_photo_renders_have_the_gradients_of_real_frames(seven_scenes_root, tmp_path):
    """Distribution of log gradient magnitudes (pooled over frames, Wasserstein distance)
    of 160x120 renders vs 7-Scenes sample frames scaled to 160x120. Procedural rooms are
    too flat (too many near-zero gradients); photo textures (the bundled photos only, no
    7-Scenes frame) bring the distance under half of theirs (about a fifth over seeds)."""
    paths = sorted(seven_scenes_root.glob("seq-01/frame-*.color.jpg"))[:400:20]
    real = np.concatenate([_log_gradients(cv2.resize(cv2.imread(str(p)), (160, 120),
                                                      interpolation=cv2.INTER_AREA))
                           for p in paths])
    distance = {}
    for mode in synthetic.TEXTURE_MODES:
        out = synthetic.generate_dataset(tmp_path / mode, num_scans=3, num_frames=4,
                                         size=(160, 120), seed=0, num_workers=1, textures=mode)
        rendered = np.concatenate([_log_gradients(cv2.imread(str(p)))
                                   for p in sorted(out.glob("scans/*/color/*.jpg"))])
        distance[mode] = scipy.stats.wasserstein_distance(rendered, real)
    assert distance["photos"] < 0.5 * distance["procedural"], distance
