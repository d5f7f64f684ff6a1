"""Infrared camera side of the soft sensor: the 32-point surface contour from a thermal image.

Camera-only (numpy, scipy and the layout): used on synthetic frames and on real camera images.
Modules, along the extraction's steps:

- ``settings``: what one configures for a camera, the quality report, the error;
- ``silhouette``: segmentation and the sub-pixel silhouette;
- ``geometry``: the fit of a solid of revolution to the silhouette, solved by ``solver`` (a
  Levenberg-Marquardt method on the normal equations);
- ``temperatures``: arc averages at the 32 contour points;
- ``contour``: the pipeline (``extract_contour``) and the elevation estimate;
- ``image``: decoding of ``sensor_msgs/Image`` payloads.

The radiometry (``deepforge_ros.radiometry``) and the contour's sampling rule
(``deepforge_ros.contour_sampling``) live outside this package because the plant's synthetic
camera applies them too; they are re-exported here for the extractor's users.
"""

from deepforge_ros.contour_sampling import (
    contour_sample_indices,
    observable_contours_of_states,
    outline_of_states,
    resample_contour,
)
from deepforge_ros.ir.contour import estimate_elevation_deg, extract_contour
from deepforge_ros.ir.settings import (
    ContourExtractionError,
    ContourExtractionSettings,
    ContourQuality,
)
from deepforge_ros.radiometry import radiance_relative, temperature_from_radiance

__all__ = [
    "ContourExtractionError",
    "ContourExtractionSettings",
    "ContourQuality",
    "contour_sample_indices",
    "estimate_elevation_deg",
    "extract_contour",
    "observable_contours_of_states",
    "outline_of_states",
    "radiance_relative",
    "resample_contour",
    "temperature_from_radiance",
]
