"""Base training config: every key a config may set, with its default (paper values
where the paper gives them: Adam, constant learning rates, ResNet18 at full width,
256x256, sets of 7). The other configs start from it and change values; on its own
it trains the paper model on the built-in synthetic dataset:

    python train.py --config configs/default.py --workdir runs/default
"""

import ml_collections


def get_config():
    """Every key a training config may set, with its default.

    Stage sub-configs (`pretrain`, `e2e`): num_steps, or num_epochs > 0 to
    count passes over the training sets instead (a pretraining epoch draws
    one random pair per set), batch_size (global, in
    pairs for pretraining and sets for e2e), learning_rate, schedule
    ("constant" as in the paper, or "cosine" with warmup_steps and
    final_lr_fraction), grad_clip_norm (0 = off), encoder_lr_scale (the
    encoder's learning rate relative to the rest: below 1 keeps pretrained
    features close to where they started), ema_decay (0 = off; else the
    stage evaluates, selects and exports a moving average of its variables,
    `training.ema_decay_at`), eval_every_steps (0: the config's).

    Data: one dataset by the flat keys (dataset, root, train_split, ...), or
    several by `train_sources` / `test_sources`, each a dict name ->
    dict(dataset, root, split, frame_range, frame_step, sets_per_scan,
    overlap_range, sampling, angle_range, weight)
    (`earnet_jax.data.sources.source_defaults()`); training draws
    from the train sources in proportion to their weights, and every test source gets its own table.
    `val_sources` (same fields) select each stage's exported model (`eval_every_steps`).

    evals: the options of evaluate.py's setups (`earnet_jax/evaluation/setups.py`), set
    with `--config.evals.<key>=...`.
    """
    stage = dict(num_steps=1000, num_epochs=0.0, batch_size=8, learning_rate=1e-4,
                 schedule="constant", warmup_steps=0, final_lr_fraction=0.0, grad_clip_norm=0.0,
                 encoder_lr_scale=1.0, ema_decay=0.0, eval_every_steps=0)
    return ml_collections.ConfigDict(dict(
        seed=0,
        stages="pretrain,e2e",  # comma-separated, run in order
        pretrain=dict(stage, batch_size=20, learning_rate=5e-4),
        # weighting: the averaging trained through (E2E_WEIGHTINGS): "confidence" is
        # EAR-Net, the others the paper's ablations (Tables 4, 5).
        e2e=dict(stage, weighting="confidence"),
        # The paper model (`earnet_jax.models.earnet.default_model_config()` holds the same
        # keys and values; tests/test_configs.py checks it). Keys: that function's comments.
        model=dict(
            encoder="resnet18",  # or "efficientnet_lite0"
            frozen_blocks=0,  # encoder units on running BatchNorm statistics, no gradient
            feature_stride=16,  # of the features the PFA correlates: 16 (paper) or 8
            num_bins=360,
            widths=(64, 128, 256),  # ResNet18 stem/layer1, layer2, layer3
            pfa_width=512,
            correlation_layout="positions",  # PFA channels: "positions" or "displacements"
            # Largest (dy, dx) offset in cells of "displacements"; None: the whole map.
            max_displacement=ml_collections.FieldReference(None, field_type=tuple),
            match_base=False,  # rotation bins: a residual on the features' matches' fit
            match_focal=0.95,  # focal length in image widths that the fit assumes
            match_intrinsics=False,  # the fit reads each image's K (training too)
            pair_fit=None,  # "epipolar": at inference, pair rotations refitted to matches
            pair_fit_matches=1024,  # matches per pair that fit reads
            pair_fit_directions=64,  # translation directions it searches
            pair_fit_confidence="head",  # fitted pairs' confidences: "head" | "inliers"
            # CARA's robust loss over the fitted pairs (None: robust's)
            pair_fit_robust=ml_collections.FieldReference(None, field_type=str),
            rotation_hidden=512,
            confidence_hidden=(512, 256),
            confidence_init="zero",  # or "scaled" (logits / confidence_scale, the paper's)
            confidence_scale=1000.0,
            decoding_window=0,  # bins each side of the peak decoded; 0: all (paper)
            symmetric_pairs=False,  # inference: decode (i, j) and (j, i), average
            num_iterations=3,  # CAO iterations T
            weighting="confidence",  # CARA edge weights; e2e.weighting sets it for training
            robust=ml_collections.FieldReference(None, field_type=str),
            robust_alpha_deg=5.0,
            dtype="float32",
            layers="auto",  # "auto" | "flax" | "cpu" (earnet_jax.models.layers)
            image_size=(256, 256),  # recorded from data.image_size
            keep_aspect_ratio=False,  # recorded from data.keep_aspect_ratio
            # (H, W) pair_fit matches and fits at in the predictors (None: image_size)
            fit_image_size=ml_collections.FieldReference(None, field_type=tuple),
        ),
        data=dict(
            dataset="synthetic",  # synthetic | scannet | 7scenes
            # Dataset root; for "synthetic" generated there when absent ("" ->
            # workdir/data/synthetic).
            root="",
            image_size=(256, 256),  # (H, W); recorded as model.image_size
            # Scale and centre-crop to image_size instead of squashing (also
            # what the exported predictor does with camera images).
            keep_aspect_ratio=False,
            set_size=7,
            overlap_range=(0.4, 0.8),
            train_split="train",
            test_split="test",
            train_sets_per_scan=100,
            test_sets_per_scan=15,
            # (first, last) frame ids, or None for all frames.
            train_frame_range=ml_collections.FieldReference(None, field_type=tuple),
            test_frame_range=ml_collections.FieldReference(None, field_type=tuple),
            frame_step=1,  # keep every k-th frame (ScanNet at 30 fps: 10)
            index_seed=0,
            augment=True,  # colour jitter (earnet_jax.data.augment)
            # Training sets and pairs in random image order (labels follow) instead of
            # frame order, so that a walk's turning direction is no prior (pipeline).
            random_image_order=False,
            # Share of training sets flipped left to right, labels mirrored to match
            # (exact: earnet_jax.data.mirror).
            mirror_probability=0.0,
            # Training images warped by their own random camera rotation, labels turned
            # with them (earnet_jax.data.rotation_augment): angles uniform in +-deg, a
            # `probability` share of the sets; zoomed in just enough that no border shows
            # at the largest angles. 0 deg = off (then indexes without intrinsics work).
            rotation_augment=dict(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, probability=1.0),
            # Train sources of ScanNet layout prepared scan by scan into shards, split over
            # the processes (earnet_jax.data.shards); each process runs shard_workers
            # processes (0: its CPUs). Validation and test sources are prepared whole.
            # shards_dir: "" = under the workdir; else a folder (one subfolder per train
            # source) that `python -m earnet_jax.data.shards` fills or has filled: a
            # manifest there made with other settings is refused.
            shards=False,
            shard_workers=0,
            shards_dir="",
            num_workers=0,  # Grain worker processes (0 = in the main process)
            read_threads=2,  # threads per process reading batches (0 = in the consumer)
            prefetch_batches=4,  # batches read ahead per process (0 = none)
            # Rendered when dataset == "synthetic" and root holds no dataset; the
            # last num_scans // 5 scans are the test split. textures: "procedural" or
            # "photos" (crops of scikit-image's bundled photos, plus the colour frames of
            # texture_frames: ((root, (first, last)), ...) 7-Scenes-layout frame ids
            # first <= k < last, each inside a train source's frame_range and no held-out one).
            synthetic=dict(num_scans=20, num_frames=100, render_size=(160, 120), seed=0,
                           textures="procedural", texture_frames=()),
            train_sources={},  # name -> source_defaults() fields; {} = the flat keys above
            test_sources={},
            # Validation: each stage exports its best model on these (earnet_jax.model_selection);
            # their frames must lie outside every train and test source (sources.check_disjoint).
            val_sources={},
            # Validation also scores every set with its images reversed, and the criterion
            # averages both orders: selection then does not reward a model that learned
            # the frames' order (what it gains in order, it loses reversed).
            val_reversed=False,
        ),
        init_from="",  # exported model dir (workdir/models/<stage>) to start from
        # Encoder weights (needs torch): a .pth state_dict of the encoder's
        # PyTorch layout, or "imagenet" (Lite0: the weights package's file).
        init_encoder="",
        eval_batch_size=8,  # sets, global
        eval_every_steps=0,  # 0 = only after training (validation: first and last step)
        eval_num_batches=4,  # test batches per periodic evaluation
        final_eval=True,  # test-set summary table after training
        final_eval_classical_sets=0,  # SIFT baseline row on this many test sets (-1 all)
        final_eval_reversed=False,  # the model rows again, each set's images reversed
        log_every_steps=20,
        checkpoint_every_steps=200,
        max_consecutive_nonfinite=10,
        distributed=False,  # jax.distributed.initialize() (multi-host)
        # Set by hand when the cluster is not detected (sharding.initialize_distributed).
        coordinator_address="",  # "host:port" of process 0
        num_processes=0,
        process_id=-1,
        evals=dict(
            batch_size=1,  # image sets per forward pass (1: the paper's timing setting)
            num_seeds=5,  # independent runs of the random-init (w/o CAI) variant
            # Ablation rows of basic / lowoverlap / cross (names of evaluation.VARIANTS).
            variants=("EAR-Net", "w/o confidence", "w/o CAI", "EAR-Net-l2", "EAR-Net-Cau",
                      "EAR-Net-GM"),
            classical_max_sets=20,  # sets per table for the SIFT baseline (0 none, -1 all)
            classical_features=2000,  # SIFT keypoints per image
            corruption_levels=(0, 2, 4, 6, 8, 10),  # outlier images k appended (corrupted)
            # Corrupted: another dataset whose scans also supply outlier images ("" = only
            # the config's own scans; needed for a single-scan dataset such as the 7-Scenes sample).
            outlier_dataset="synthetic",
            outlier_root="",
            outlier_split="test",
            sevenscenes_root="",  # cross-dataset roots ("" = skip that dataset)
            dtu_root="",  # MVSNet (Cameras/, Rectified/) or IDR / NeuS (scan*/cameras*.npz)
            cross_angle_range=(5.0, 30.0),  # DTU sets: pairwise viewing angle, degrees
            cross_sets_per_scan=20,  # sets sampled per cross-dataset scan (paper: 20 / 100)
            cross_frame_step=1,  # keep every s-th frame of a cross-dataset scan
            lowoverlap_range=(0.1, 0.2),  # pairwise overlap of the low-overlap sets
            large_min_frames=3000,  # large: scans with more frames (paper: 3000)
            large_frame_step=1,  # large: keep every s-th frame
            large_max_scans=0,  # large: at most this many scans (0 = all)
            large_classical=False,  # large: also the SIFT baseline on the view graph
            frustum_every=5,  # large: draw every k-th camera in the frustum figure
            max_sets=0,  # at most this many sets per table (0 = all)
            seed=0,  # seed of the random-init variant
            # pairs: a SuperGlue-format list and the folder its image names are relative to
            pairs_file="",
            pairs_root="",
        ),
    ))
