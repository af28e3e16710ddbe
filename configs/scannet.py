"""ScanNet base config (paper Sec. 4.1): the paper's data (trainval / test scans, every
10th frame, 150 / 15 sets per scan at 256x256, 8 loader workers; the train scans
prepared in shards over the hosts, `data.shards`) and a cluster-sized
evaluation, logging and checkpoint cadence. configs/scannet_pretrain.py and
configs/scannet_e2e.py start from it and set the stage and its optimiser.
"""

from configs import default


def get_config():
    """configs/default.py with the paper's ScanNet data and a cluster-sized cadence."""
    config = default.get_config()
    config.data.update(dataset="scannet", root="data/scannet", image_size=(256, 256),
                       train_split="trainval", test_split="test", frame_step=10,
                       train_sets_per_scan=150, test_sets_per_scan=15, num_workers=8, shards=True)
    config.eval_batch_size = 8
    config.eval_every_steps = 5000
    config.eval_num_batches = 20
    config.log_every_steps = 100
    config.checkpoint_every_steps = 2000
    return config
