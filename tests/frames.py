"""IR frames of the simulated camera for tests that need a real one (no ROS)."""

from __future__ import annotations

import numpy as np


def billet_frame_s0(seed: int) -> np.ndarray:
    """The camera's frame (1 K noise) of a billet out of the oven at 1200 C after a 10 s
    transport, before stroke 1: the frame contour s0 is extracted from."""
    from sim_plant.camera import CameraSettings, IRCamera
    from sim_plant.process import Plant

    plant = Plant()
    state = plant.start(1200.0, 10.0)
    return IRCamera(CameraSettings(noise_sigma_k=1.0), seed=seed).render_plant(
        plant.mesh, state.coords, state.temperature_c)
