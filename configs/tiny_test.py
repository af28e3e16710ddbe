"""Tiny model and data for tests (seconds per stage on a CPU); not for results.

    python train.py --config configs/tiny_test.py --workdir /tmp/tiny
"""

from configs import default


def get_config():
    config = default.get_config()
    config.model.update(widths=(8, 8, 16), pfa_width=16, rotation_hidden=32,
                        confidence_hidden=(16, 8), num_bins=36)
    config.data.update(image_size=(32, 32), set_size=4, train_sets_per_scan=4, test_sets_per_scan=2,
                       num_workers=0)
    config.data.synthetic.update(num_scans=2, num_frames=24, render_size=(48, 36))
    config.pretrain.update(num_steps=6, batch_size=8, learning_rate=1e-3)
    config.e2e.update(num_steps=6, batch_size=4, learning_rate=1e-3)
    config.eval_batch_size = 4
    config.log_every_steps = 2
    config.checkpoint_every_steps = 2
    return config
