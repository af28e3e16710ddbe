"""ScanNet end-to-end training with the paper's settings (Sec. 4.1): 50 epochs, Adam,
lr 1e-4, batch 8 sets of 7, T = 3 CAO iterations, confidences starting at 0.5 by
dividing the last logits by a large constant (the paper's way).

    python train.py --config configs/scannet_e2e.py --config.data.root=/path/to/scannet \
        --config.init_from=runs/scannet_pretrain/models/pretrain --workdir runs/scannet_e2e

Starts from the model exported by configs/scannet_pretrain.py (init_from);
the final table also shows that model with uniform-weight averaging.
"""

from earnet_jax import training


def get_config():
    config = training.default_config()
    config.stages = "e2e"
    config.init_from = "runs/scannet_pretrain/models/pretrain"
    config.model.update(num_iterations=3, confidence_init="scaled", confidence_scale=1000.0)
    config.data.update(dataset="scannet", root="data/scannet", image_size=256,
                       train_split="trainval", test_split="test", frame_step=10,
                       train_sets_per_scan=150, test_sets_per_scan=15, num_workers=8)
    config.e2e.update(num_epochs=50, batch_size=8, learning_rate=1e-4, schedule="constant")
    config.eval_batch_size = 8
    config.eval_every_steps = 5000
    config.eval_num_batches = 20
    config.log_every_steps = 100
    config.checkpoint_every_steps = 2000
    return config
