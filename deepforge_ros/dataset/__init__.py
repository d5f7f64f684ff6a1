"""The dataset contract: what a training sample of the soft sensor is (docs/dataset_format.md).

Owned by neither the plant nor the network: ``sim_plant.dataset`` (the plant's cycles) and
``deepforge_ros.dataset.vtu`` (a user's FE results as a VTU time series) write it,
``deepforge_ros.model`` reads it. This package imports only numpy, the layout and the contour
sampling rule (and meshio, in the VTU importer).
"""

from deepforge_ros.dataset.schema import (
    ARRAYS,
    FORMAT_NAME,
    FORMAT_VERSION,
    PLANT_PARAMETERS,
    ArraySpec,
    Dataset,
    DatasetFormatError,
    content_checksum,
    strategy_rows,
    validate_arrays,
)
from deepforge_ros.dataset.store import load, migrate, write

__all__ = [
    "ARRAYS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PLANT_PARAMETERS",
    "ArraySpec",
    "Dataset",
    "DatasetFormatError",
    "content_checksum",
    "load",
    "migrate",
    "strategy_rows",
    "validate_arrays",
    "write",
]
