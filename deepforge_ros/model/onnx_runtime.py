"""The soft sensor's network as ONNX, run by onnxruntime (the batch-1 path of the graph).

``export_onnx`` writes a checkpoint's network (normalized inputs -> normalized outputs, every
head, a dynamic batch) with torch's exporter, and stamps the checkpoint's model id into the
file's metadata. ``OnnxNetwork`` runs such a file on one onnxruntime thread and refuses a file
whose model id is not the checkpoint's, so a stale export next to a retrained checkpoint can
never be used. ONNX is also what a user deploys to other runtimes.

The sidecar of a checkpoint ``x.pt`` is ``x.onnx``; ``deepforge train`` writes it and
``deepforge export-onnx`` rewrites it. The MPC's factorized rollouts (``frozen``) stay in
numpy: at its batch sizes the two are equal (benchmarks/bench_soft_sensor.py).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from deepforge_ros.model.network import DeepForgeNet

MODEL_ID_KEY = "deepforge_model_id"
INPUTS = ("contours", "strategy")
OUTPUTS_WITH_HEADS = ("states", "contour", "state_scale", "contour_scale")


class OnnxError(RuntimeError):
    """An ONNX file that cannot serve this checkpoint; the message says why."""


def sidecar_path(checkpoint: Path | str) -> Path:
    """The ONNX file that belongs next to a checkpoint (``x.pt`` -> ``x.onnx``)."""
    return Path(checkpoint).with_suffix(".onnx")


class _Export(torch.nn.Module):
    """All heads of a network as a tuple of tensors (what the exporter traces)."""

    def __init__(self, network: DeepForgeNet) -> None:
        super().__init__()
        self.network = network

    def forward(self, contours: torch.Tensor, strategy: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.network.forward_all(contours, strategy)
        if out.contour is None or out.state_scale is None or out.contour_scale is None:
            return (out.states,)
        return out.states, out.contour, out.state_scale, out.contour_scale


def export_onnx(network: DeepForgeNet, model_id: str, output: Path | str) -> Path:
    """Write the network as ONNX (opset of torch's exporter), stamped with ``model_id``.

    Written to a temporary name and renamed, so a reader never sees half a file.
    """
    import onnx

    output = Path(output)
    network = network.eval()
    names = OUTPUTS_WITH_HEADS if network.config.has_uncertainty else OUTPUTS_WITH_HEADS[:1]
    batch = torch.export.Dim("batch", min=1)
    example = (torch.zeros(2, 3, 32), torch.zeros(2, 9))
    tmp = output.with_name(output.name + ".tmp")
    exporter_log = logging.getLogger("torch.onnx")
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)  # its notes on unrelated torchvision ops
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")  # the exporter's deprecation notes on torch itself
            program = torch.onnx.export(_Export(network).eval(), example,
                                        input_names=list(INPUTS), output_names=list(names),
                                        dynamo=True, verbose=False,
                                        dynamic_shapes=({0: batch}, {0: batch}))
    finally:
        exporter_log.setLevel(level)
    if program is None:
        raise OnnxError("torch.onnx.export returned no program")
    model = program.model_proto
    entry = model.metadata_props.add()
    entry.key, entry.value = MODEL_ID_KEY, model_id
    onnx.save_model(model, str(tmp))
    tmp.replace(output)
    return output


class OnnxNetwork:
    """An exported network on onnxruntime, bound to one model id.

    Raises (constructor):
        OnnxError: onnxruntime is missing, the file is unreadable, or it belongs to another
            model.
    """

    def __init__(self, path: Path | str, model_id: str, threads: int = 1) -> None:
        try:
            import onnxruntime as ort
        except ImportError as error:
            raise OnnxError(f"onnxruntime is not installed ({error})") from error
        self.path = Path(path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self.session = ort.InferenceSession(str(self.path), options,
                                                providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types
            raise OnnxError(f"{self.path}: cannot load ({str(error).splitlines()[0]})") from error
        stamped = self.session.get_modelmeta().custom_metadata_map.get(MODEL_ID_KEY)
        if stamped != model_id:
            raise OnnxError(f"{self.path} was exported from model {stamped}, not {model_id} "
                            "(re-export it: deepforge export-onnx)")
        self.outputs = tuple(o.name for o in self.session.get_outputs())
        self.has_heads = self.outputs == OUTPUTS_WITH_HEADS

    def run(self, contours: npt.NDArray[np.float32], strategy: npt.NDArray[np.float32]
            ) -> list[Any]:
        """Normalized (B, 3, 32) and (B, 9) -> the normalized outputs, in ``self.outputs``."""
        return self.session.run(None, {INPUTS[0]: np.ascontiguousarray(contours),
                                       INPUTS[1]: np.ascontiguousarray(strategy)})


__all__ = ["MODEL_ID_KEY", "OnnxError", "OnnxNetwork", "export_onnx", "sidecar_path"]
