"""Small real-data run on the shared 7-Scenes sample: trains on frames 0-399, tests on
frames 400-499 of the same sequence (both stages, CPU-sized like configs/synthetic.py).

    python train.py --config configs/sevenscenes_sample.py --workdir runs/7scenes_sample
    python train.py --config configs/sevenscenes_sample.py \
        --config.data.root=/path/to/7scenes-sample --workdir runs/7scenes_sample

data.root is relative to the current directory (default: the shared folder
beside the repository, ../shared/data/7scenes-sample).
"""

from configs import default


def get_config():
    config = default.get_config()
    config.model.update(widths=(16, 32, 64), pfa_width=128, rotation_hidden=128,
                        confidence_hidden=(64, 32), num_bins=72)
    config.data.update(dataset="7scenes", root="../shared/data/7scenes-sample", image_size=(96, 96),
                       train_split="all", test_split="all", train_frame_range=(0, 400),
                       test_frame_range=(400, 500), frame_step=2, train_sets_per_scan=400,
                       test_sets_per_scan=15)
    config.pretrain.update(num_steps=1000, batch_size=20, learning_rate=1e-3,
                           schedule="cosine", warmup_steps=50, final_lr_fraction=0.05)
    config.e2e.update(num_steps=300, batch_size=8, learning_rate=3e-4, schedule="cosine",
                      warmup_steps=20, final_lr_fraction=0.05)
    config.eval_batch_size = 8
    config.eval_every_steps = 500
    config.eval_num_batches = 2
    config.log_every_steps = 50
    config.checkpoint_every_steps = 200
    return config
