"""ScanNet pair pretraining with the paper's settings (Sec. 4.1): 30 epochs, Adam, lr 5e-4,
batch 20 pairs, 256x256 images, full-width ResNet18 encoder, 360 bins.

    python train.py --config configs/scannet_pretrain.py \
        --config.data.root=/path/to/scannet --workdir runs/scannet_pretrain

Training sets: 150 per scan of the 1513 train + val scans; test: 15 per scan
of the 100 test scans (paper: 1485 sets). One epoch draws one random pair
from every training set. The exported model (workdir/models/pretrain) is
what configs/scannet_e2e.py starts from. Add
--config.init_encoder=resnet18.pth (a torchvision state_dict) for an ImageNet-initialised encoder.
"""

from configs import scannet


def get_config():
    config = scannet.get_config()
    config.stages = "pretrain"
    config.pretrain.update(num_epochs=30, batch_size=20, learning_rate=5e-4, schedule="constant")
    return config
