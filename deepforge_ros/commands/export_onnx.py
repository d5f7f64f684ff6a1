"""`deepforge export-onnx`: write a checkpoint's network as ONNX next to it (the fast path)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge export-onnx`` to its parser."""
    parser.add_argument("--checkpoint", default=None,
                        help="soft-sensor checkpoint (default: the shipped one)")
    parser.add_argument("--output", default=None,
                        help="ONNX file (default: the checkpoint's sidecar, x.pt -> x.onnx, "
                             "which the soft sensor picks up)")


def run(args: argparse.Namespace) -> int:
    """Export and check the file against torch; exit 2 on a bad checkpoint or export."""
    import numpy as np
    import torch

    from deepforge_ros.model.checkpoint import CheckpointError, load_checkpoint
    from deepforge_ros.model.inference import default_checkpoint_path
    from deepforge_ros.model.onnx_runtime import OnnxError, OnnxNetwork, export_onnx, sidecar_path

    try:
        path = args.checkpoint or default_checkpoint_path()
        checkpoint = load_checkpoint(path)
        output = export_onnx(checkpoint.network, checkpoint.model_id,
                             args.output or sidecar_path(path))
        runtime = OnnxNetwork(output, checkpoint.model_id)
    except (CheckpointError, FileNotFoundError, OnnxError, OSError) as error:
        print(f"deepforge export-onnx: {error}", file=sys.stderr)
        return 2
    generator = torch.Generator().manual_seed(0)
    contours, strategy = torch.rand(64, 3, 32, generator=generator), torch.rand(
        64, 9, generator=generator)
    with torch.inference_mode():
        reference = checkpoint.network.forward_all(contours, strategy)
    got = runtime.run(contours.numpy(), strategy.numpy())
    worst = float(np.abs(got[0] - reference.states.numpy()).max())
    print(f"{output}: model {checkpoint.model_id}, outputs {', '.join(runtime.outputs)}; "
          f"largest difference to torch {worst:.2e} (normalized) on 64 random inputs")
    return 0
