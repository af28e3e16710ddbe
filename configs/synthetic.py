"""Built-in default job: synthetic rooms, pair pretraining, then end-to-end (CPU-sized).

    python train.py --config configs/synthetic.py --workdir runs/synthetic

Renders the synthetic dataset into workdir/data/synthetic when absent (or
uses --config.data.root=DIR), samples 7-image sets with pairwise overlap in
[0.4, 0.8], trains both stages and prints the test-set table (identity,
pretrained model with uniform averaging, end-to-end EAR-Net). Sized for
<= 15 minutes on a 2-core CPU, data and compiles included (about 9 minutes
on a shared 2-core machine): 120 rooms, 80x80 images, the ResNet18 layout at
a quarter of the width, 72 bins, far fewer steps than the paper. Test-set
error shrinks mostly with more rooms (scene variety), then with resolution.
Confidences start at exactly 0.5 by a zero-initialised last layer.
"""

from configs import default


def get_config():
    config = default.get_config()
    config.model.update(widths=(16, 32, 64), pfa_width=128, rotation_hidden=128,
                        confidence_hidden=(64, 32), num_bins=72, confidence_init="zero")
    config.data.update(image_size=(80, 80), train_sets_per_scan=60, test_sets_per_scan=15,
                       num_workers=0)
    config.data.synthetic.update(num_scans=120, num_frames=50, render_size=(96, 72))
    config.pretrain.update(num_steps=2400, batch_size=20, learning_rate=1e-3,
                           schedule="cosine", warmup_steps=50, final_lr_fraction=0.05)
    config.e2e.update(num_steps=500, batch_size=8, learning_rate=5e-4, schedule="cosine",
                      warmup_steps=20, final_lr_fraction=0.05)
    config.eval_batch_size = 16
    config.eval_every_steps = 800
    config.eval_num_batches = 2
    config.log_every_steps = 50
    config.checkpoint_every_steps = 200
    return config
