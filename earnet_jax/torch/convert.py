"""Checkpoint conversion between earnet-jax and PyTorch (needs the `torch` extra).

Export a trained model as a `torch_model.TorchEARNet` state_dict:
    python -m earnet_jax.torch.convert --checkpoint DIR --out earnet.safetensors
    python -m earnet_jax.torch.convert --checkpoint DIR --out earnet.pth --format pth
Export works for either encoder (model config key `encoder`). Import
pretrained encoder weights into a checkpoint, writing a new checkpoint (same
layout, same model config): a `.pth` state_dict (torchvision ResNet18 or
EfficientNet-PyTorch Lite0 keys, matching the checkpoint's encoder) or
"imagenet" (see `torch_model.load_pretrained_encoder`):
    python -m earnet_jax.torch.convert --encoder_weights imagenet --checkpoint DIR --out DIR2
    python -m earnet_jax.torch.convert --encoder_weights resnet18.pth --checkpoint DIR --out DIR2
(`--torchvision_resnet18 resnet18.pth` is the older spelling of the latter.)

DIR is what `run_dir.load_model` reads: a training workdir (its models/e2e,
else models/pretrain), an exported model dir (e.g. `workdir/models/e2e`) or a
checkpoint dir (e.g. `workdir/checkpoints/e2e`); DIR2 is written by
`run_dir.save_model` (the model config only). To build the matching module:
`torch_model.build_torch_model(model_config, torch_model.feature_positions(variables))`.
"""

import sys

import torch
from absl import app, flags

from earnet_jax import run_dir
from earnet_jax.torch import modules as torch_model

FLAGS = flags.FLAGS
flags.DEFINE_string("checkpoint", None,
                    "Workdir, exported model dir or checkpoint dir (as read by load_model).")
flags.DEFINE_string("out", None, "Output file (export) or checkpoint directory (import).")
flags.DEFINE_enum("format", "safetensors", ["safetensors", "pth"], "Export file format.")
flags.DEFINE_string("encoder_weights", None,
                    "Encoder weights to import into --checkpoint: a .pth state_dict for the "
                    "checkpoint's encoder, or 'imagenet'.")
flags.DEFINE_string("torchvision_resnet18", None,
                    "torchvision resnet18 .pth to import (same as --encoder_weights).")


def export_state_dict(checkpoint_dir, out, fmt="safetensors"):
    """Writes the TorchEARNet state_dict of the checkpoint to `out` (safetensors or pth)."""
    _, variables = run_dir.load_model(checkpoint_dir)
    state = torch_model.jax_to_torch_state_dict(variables)
    if fmt == "safetensors":
        from safetensors.torch import save_file

        save_file(state, str(out))
    else:
        torch.save(state, out)


def import_encoder_weights(spec, checkpoint_dir, out_dir):
    """Checkpoint `checkpoint_dir` with its encoder taken from `spec` (a `.pth` path or
    "imagenet", as `torch_model.load_pretrained_encoder`), written to `out_dir`."""
    model_config, variables = run_dir.load_model(checkpoint_dir)
    variables = torch_model.load_pretrained_encoder(spec, variables, model_config.encoder)
    run_dir.save_model(out_dir, variables, model_config)


def main(argv):
    del argv
    if not FLAGS.checkpoint or not FLAGS.out:
        raise app.UsageError("--checkpoint and --out are required")
    if FLAGS.encoder_weights and FLAGS.torchvision_resnet18:
        raise app.UsageError("give --encoder_weights or --torchvision_resnet18, not both")
    weights = FLAGS.encoder_weights or FLAGS.torchvision_resnet18
    if weights:
        import_encoder_weights(weights, FLAGS.checkpoint, FLAGS.out)
    else:
        export_state_dict(FLAGS.checkpoint, FLAGS.out, FLAGS.format)
    print(f"wrote {FLAGS.out}", file=sys.stderr)


if __name__ == "__main__":
    app.run(main)
