"""Reference inputs and a reference predictor for checking and timing the MPC.

``paper_case_histories``: the three decision points of the paper case with contours measured
from synthetic IR frames of the plant; ``TorchReference``: the soft sensor's plain torch path,
which the MPC's factorized, frozen rollouts must reproduce. Used by ``benchmarks/bench_mpc.py``
and ``tests/test_mpc.py``; evaluation layer (it runs the plant).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch

from deepforge_ros.control.closed_loop import PAPER_CASE, measure_contour
from deepforge_ros.control.mpc import History
from deepforge_ros.model.inference import SoftSensor, validate_inputs
from sim_plant.camera import CameraSettings, IRCamera
from sim_plant.process import Plant


def paper_case_histories() -> list[History]:
    """The three decision points of the paper case, with measured contours."""
    plant = Plant()
    camera = IRCamera(CameraSettings(noise_sigma_k=PAPER_CASE.ir_noise_k), seed=1)
    state = plant.start(PAPER_CASE.oven_temperature_c, PAPER_CASE.transport_time_s)
    contours = [measure_contour(camera, plant, state)]
    waits = [float(PAPER_CASE.forced_first_wait_s or 10.0), 10.0]
    out = [History(list(contours), [], PAPER_CASE.transport_time_s)]
    for k in (1, 2):
        plant.stroke(state, 0.1)
        plant.wait(state, waits[k - 1])
        contours.append(measure_contour(camera, plant, state))
        out.append(History(list(contours), waits[:k], PAPER_CASE.transport_time_s))
    return out


class TorchReference:
    """The soft sensor's torch path, with ``predict`` only: the MPC evaluates it without shortcuts.

    The path: validate, normalize, ``DeepForgeNet`` under inference mode on one thread,
    denormalize.
    """

    def __init__(self, sensor: SoftSensor) -> None:
        self.sensor = sensor

    def predict(self, contours_c: npt.ArrayLike, strategy_rows: npt.ArrayLike
                ) -> npt.NDArray[np.float32]:
        """Predict (B, 6, 21, 11) states through the torch network (as ``SoftSensor.predict``)."""
        c, r = (torch.from_numpy(a) for a in validate_inputs(contours_c, strategy_rows))
        norm = self.sensor.normalization
        with torch.inference_mode():
            out = self.sensor.network(norm.contours(c, (c != 0).any(2)),
                                      norm.strategy(r, (r != 0).any(2)))
            return norm.physical_outputs(out).numpy()


__all__ = ["TorchReference", "paper_case_histories"]
