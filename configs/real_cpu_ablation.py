"""The levers of issue 21 one at a time, on a shortened `configs/real_cpu.py` (pretraining
only: 300 steps, 20 synthetic rooms, no SIFT rows), each against the base with 3 seeds:

    python benchmarks/seeds.py --config configs/real_cpu_ablation.py --seeds 3 \
        --workdir runs/ablation \
        --variant "rotaug:config=configs/real_cpu_ablation.py:rotaug" \
        --variant "photos:config=configs/real_cpu_ablation.py:photos" \
        --variant "wide:config=configs/real_cpu_ablation.py:wide" \
        --variant "ema:config=configs/real_cpu_ablation.py:ema" \
        --variant "order:config=configs/real_cpu_ablation.py:order"

The argument after the path (`configs/real_cpu_ablation.py:LEVER`) picks the lever:

  base    configs/real_cpu.py as it was before these levers (real sets sampled by overlap,
          frame order, validation in index order; the PFA on stride-16 features by
          position, no match fit, pairs read one way), the shortened schedule.
  rotaug  exact rotation augmentation (`data.rotation_augment`): yaw +-3, pitch +-2,
          roll +-8 deg (zoom 1.36-1.40, docs/rotation_augment.md) on half of the sets.
  photos  synthetic rooms textured with photographs: scikit-image's samples and the
          colour frames of both real sources' training ranges.
  wide    wider baselines: real training sets sampled by pairwise angle (5-30 deg) with
          the overlap bound lowered to 0.2.
  ema     a moving average of the variables (decay 0.99) is what is validated and
          exported (`training.ema_decay_at`).
  order   training pairs and sets in random image order (`data.random_image_order`),
          not frame order.

Levers combine with "+" (`configs/real_cpu_ablation.py:wide+ema`).

The validation split and model selection (the first lever) are on in every variant;
their effect is read from the full config's runs (selected against last step).
"""

from configs import real_cpu

LEVERS = ("base", "rotaug", "photos", "wide", "ema", "order")


def get_config(lever="base"):
    levers = set(lever.split("+"))
    if not levers <= set(LEVERS):
        raise ValueError(f"real_cpu_ablation: lever must be one of {LEVERS} or several "
                         f"joined by '+', got {lever!r}")
    config = real_cpu.get_config()
    config.data.synthetic.num_scans = 20
    config.pretrain.update(num_steps=300, warmup_steps=20, eval_every_steps=100)
    config.e2e.update(num_steps=0, warmup_steps=0)
    config.final_eval_classical_sets = 0
    train = config.data.train_sources
    # The base: real_cpu without the levers it has since adopted (wide, order).
    for name, overlap in (("sevenscenes", None), ("hololens", real_cpu.HOLOLENS_OVERLAP)):
        train[name].update(sampling=None, angle_range=None, overlap_range=overlap)
    config.data.update(random_image_order=False, val_reversed=False)
    config.model.update(correlation_layout="positions", feature_stride=16,  # and its model
                        max_displacement=None, match_base=False, symmetric_pairs=False)
    if "rotaug" in levers:
        config.data.rotation_augment.update(yaw_deg=3.0, pitch_deg=2.0, roll_deg=8.0,
                                            probability=0.5)
    if "photos" in levers:
        config.data.synthetic.update(textures="photos", texture_frames=(
            (real_cpu.SEVEN_SCENES, tuple(train.sevenscenes.frame_range)),
            (real_cpu.HOLOLENS, tuple(train.hololens.frame_range))))
    if "wide" in levers:
        for name in ("sevenscenes", "hololens"):
            train[name].update(real_cpu.WIDE)
    if "ema" in levers:
        config.pretrain.ema_decay = 0.99
    if "order" in levers:
        config.data.random_image_order = True
    return config
