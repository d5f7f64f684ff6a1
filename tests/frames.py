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


def cycle_frames(waits: tuple[float, float, float] = (10.0, 10.0, 10.0), press: object = None,
                 seed: int = 0) -> list[np.ndarray]:
    """The camera's frames (2 K noise) of s0, s1, s2 of a 1200 C part with 10 s transport and
    these waits, on the nominal plant or a press of ``sim_plant.variation`` (its plant, dies
    and emissivities), as the closed loop renders them."""
    from dataclasses import replace

    from deepforge_ros.control.closed_loop import NOMINAL_CASE, ClosedLoop, _camera
    from deepforge_ros.control.mpc import MPCSettings

    loop = ClosedLoop(None, MPCSettings(), press=press)  # type: ignore[arg-type]
    camera = _camera(replace(NOMINAL_CASE, seed=seed), loop.press)
    plant = loop.plant
    state = plant.start(1200.0, 10.0, loop.default_dies)
    frames = [camera.render_plant(plant.mesh, state.coords, state.temperature_c)]
    for k in range(2):
        plant.stroke(state, 0.1)
        plant.wait(state, waits[k])
        frames.append(camera.render_plant(plant.mesh, state.coords, state.temperature_c))
    return frames
