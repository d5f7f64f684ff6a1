"""Settings, quality report and error of the contour extraction.

What one configures for a camera (``ContourExtractionSettings``), what an extraction reports
(``ContourQuality``) and its error (``ContourExtractionError``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]


class ContourExtractionError(ValueError):
    """The image cannot give a contour; the message says why."""


@dataclass(frozen=True)
class ContourExtractionSettings:
    """What one configures for a camera in the press cell.

    Attributes:
        elevation_deg: viewing direction above horizontal, in (0, 90).
        threshold_c: pixels above this are workpiece: above the background and the dies,
            below the coldest surface point (a die above it merges with the part).
        wavelength_um: the camera's effective wavelength, used to place silhouette edges at
            half radiance; None = band-integrated (T^4).
        edge_margin_px: how far from the silhouette (and from the rim crease) samples must stay
            to be free of the optics blur: about 3 PSF sigmas (3 px for a 1 px PSF).
        lateral_half_angle_deg: half the azimuth range averaged on the lateral surface around
            the front meridian (grazing views beyond it are foreshortened).
        extrapolation_window_px: least length of the clean profile used to extrapolate
            blurred points (at least the gap it bridges), px of height on the lateral surface
            and of image distance from the rim on the top face.
        extrapolation_degree: polynomial degree of that extrapolation.
        min_workpiece_px: smaller segmented components are rejected.
        max_invalid_fraction: largest tolerated fraction of NaN/inf pixels (dead pixels); such
            pixels are treated as background and the holes they leave in the part are filled.
            0 = any non-finite pixel is an error.
        px_per_mm: optional image scale, only to report sizes in mm.
    """

    elevation_deg: float = 30.0
    threshold_c: float = 500.0
    wavelength_um: float | None = 3.9
    edge_margin_px: float = 3.0
    lateral_half_angle_deg: float = 45.0
    extrapolation_window_px: float = 5.0
    extrapolation_degree: int = 2
    min_workpiece_px: int = 200
    max_invalid_fraction: float = 0.0
    px_per_mm: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.elevation_deg < 90.0:
            raise ValueError(f"elevation_deg must be in (0, 90), got {self.elevation_deg}")
        if self.edge_margin_px < 0.0 or self.extrapolation_window_px <= 0.0:
            raise ValueError("edge_margin_px must be >= 0 and extrapolation_window_px > 0")
        if not 0.0 < self.lateral_half_angle_deg < 90.0:
            raise ValueError("lateral_half_angle_deg must be in (0, 90)")
        if self.extrapolation_degree not in (0, 1, 2):
            raise ValueError("extrapolation_degree must be 0, 1 or 2")
        if not 0.0 <= self.max_invalid_fraction < 1.0:
            raise ValueError("max_invalid_fraction must be in [0, 1)")


@dataclass(frozen=True)
class ContourQuality:
    """How the contour was obtained, for diagnostics and plausibility checks.

    Image coordinates are (row, column) of the full frame, pixel centres at integers; sizes in
    px (and mm when the settings give a scale). ``samples`` and ``extrapolated`` follow the 32
    contour points. ``elevation_check_deg`` is the elevation the top face's curvature suggests
    (one fixed-point step of ``estimate_elevation_deg``), NaN on a part whose top face is
    narrower than the part below it (a barrel hides the top face's rim radius, so the
    elevation is calibrated on an undeformed billet); ``ok`` is False, with the reason in
    ``message``, when it disagrees with the settings or the silhouette is not symmetric.
    """

    ok: bool
    message: str
    workpiece_px: int
    invalid_px: int
    background_c: float
    axis_col: float
    bottom_row: float
    top_row: float
    height_px: float
    bottom_radius_px: float
    top_radius_px: float
    max_radius_px: float
    samples: IntArray
    extrapolated: BoolArray
    elevation_check_deg: float
    height_mm: float | None = None
    top_radius_mm: float | None = None

