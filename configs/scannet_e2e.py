"""ScanNet end-to-end training with the paper's settings (Sec. 4.1): 50 epochs, Adam,
lr 1e-4, batch 8 sets of 7, T = 3 CAO iterations, confidences starting at 0.5 by
dividing the last logits by a large constant (the paper's way).

    python train.py --config configs/scannet_e2e.py --config.data.root=/path/to/scannet \
        --config.init_from=runs/scannet_pretrain/models/pretrain --workdir runs/scannet_e2e

Starts from the model exported by configs/scannet_pretrain.py (init_from);
the final table also shows that model with uniform-weight averaging.
"""

from configs import scannet


def get_config():
    config = scannet.get_config()
    config.stages = "e2e"
    config.init_from = "runs/scannet_pretrain/models/pretrain"
    config.model.update(num_iterations=3, confidence_init="scaled", confidence_scale=1000.0)
    config.e2e.update(num_epochs=50, batch_size=8, learning_rate=1e-4, schedule="constant")
    return config
