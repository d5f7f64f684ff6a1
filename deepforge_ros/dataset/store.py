"""Writing and reading dataset files (one compressed ``.npz``, docs/dataset_format.md).

``write`` validates the arrays, adds the contract's metadata (format, version, units, node
layout, content checksum) to the producer's and writes the file atomically. ``load`` reads
version 3 and the plant's earlier versions 1 and 2 (same arrays, metadata without the
contract's fields; version 1 lacks ``observed_contours_c``), verifies the checksum where there
is one, and reports every problem in one line naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from deepforge_ros.dataset.schema import (
    ARRAY_NAMES,
    FORMAT_NAME,
    FORMAT_VERSION,
    READABLE_VERSIONS,
    Dataset,
    DatasetFormatError,
    canonical,
    content_checksum,
    contract_metadata,
    validate_arrays,
)

_METADATA_KEY = "metadata"


def write(path: Path | str, arrays: dict[str, Any], metadata: dict[str, Any]) -> dict[str, Any]:
    """Write a version-3 dataset file; return the metadata as written.

    Args:
        path: the ``.npz`` to write (replaced atomically: a killed writer leaves no partial
            file under this name).
        arrays: the contract's arrays (``schema.ARRAYS``), any dtype convertible to its own.
        metadata: the producer's metadata (JSON-serializable; the contract's keys override
            keys of the same name).

    Raises:
        DatasetFormatError: the arrays do not follow the contract.
    """
    path = Path(path)
    validate_arrays(arrays, str(path))
    data = canonical(arrays)
    meta = {**metadata, **contract_metadata(), "content_sha256": content_checksum(data)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    entries: dict[str, Any] = {**data, _METADATA_KEY: np.array(json.dumps(meta, default=str))}
    np.savez_compressed(tmp, **entries)
    os.replace(tmp, path)
    return meta


def _version(meta: dict[str, Any], names: set[str], where: str) -> int:
    if "format" in meta and meta["format"] != FORMAT_NAME:
        raise DatasetFormatError(f"{where}: format {meta['format']!r} is not {FORMAT_NAME!r}")
    version = meta.get("format_version", 2 if "observed_contours_c" in names else 1)
    if not isinstance(version, int) or version not in READABLE_VERSIONS:
        raise DatasetFormatError(f"{where}: format version {version!r} is not readable by this "
                                 f"version of deepforge (reads {list(READABLE_VERSIONS)})")
    return version


def load(path: Path | str, verify: bool = True) -> Dataset:
    """Load a dataset file of any readable version.

    Args:
        path: the ``.npz``.
        verify: check the content checksum of a version-3 file (a changed array is an error).

    Raises:
        DatasetFormatError: the file is missing, unreadable or does not follow the contract;
            one line naming the file and the problem.
    """
    path = Path(path)
    where = str(path)
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise DatasetFormatError(f"cannot read dataset {where}: {error.strerror or error}") \
            from error
    try:
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            if _METADATA_KEY not in names:
                raise DatasetFormatError(f"{where}: not a dataset (no metadata)")
            meta = json.loads(str(data[_METADATA_KEY]))
            arrays = {name: data[name] for name in ARRAY_NAMES if name in names}
    except DatasetFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise DatasetFormatError(f"cannot read dataset {where}: {error}") from error
    if not isinstance(meta, dict):
        raise DatasetFormatError(f"{where}: metadata is not a JSON object")
    version = _version(meta, names, where)
    if version == 1 and "observed_contours_c" not in arrays:
        # Version 1 had only the nodal contours; readers that need observed ones say so.
        check = dict(arrays, observed_contours_c=arrays.get("contours_c"))
        validate_arrays({k: v for k, v in check.items() if v is not None}, where)
    else:
        validate_arrays(arrays, where)
    data_c = canonical(arrays)
    checksum = content_checksum(data_c)
    if version >= 3 and verify and meta.get("content_sha256") != checksum:
        raise DatasetFormatError(f"{where}: content checksum mismatch (arrays changed after "
                                 "writing, or a damaged file)")
    meta = dict(meta, format_version=version)
    return Dataset(
        oven_temperature_c=data_c["oven_temperature_c"],
        transport_time_s=data_c["transport_time_s"],
        upsetting_times_s=data_c["upsetting_times_s"],
        wait_times_s=data_c["wait_times_s"],
        contours_c=data_c["contours_c"],
        observed_contours_c=data_c.get("observed_contours_c"),
        states=data_c["states"],
        below_ar3=data_c.get("below_ar3"),
        cycle_index=data_c["cycle_index"],
        metadata=meta,
        sha256=hashlib.sha256(raw).hexdigest(),
        die_force_kn=data_c.get("die_force_kn"),
        die_thermocouple_c=data_c.get("die_thermocouple_c"),
        plant_parameters=data_c.get("plant_parameters"),
        content_sha256=checksum,
    )


def migrate(source: Path | str, output: Path | str) -> dict[str, Any]:
    """Rewrite a version-1 or -2 file as version 3 (same arrays, the contract's metadata).

    Raises:
        DatasetFormatError: the source cannot be read, or has no observed contours (version 1:
            re-generate it, its camera-side contours cannot be made up).
    """
    dataset = load(source)
    if dataset.observed_contours_c is None:
        raise DatasetFormatError(f"{source}: version 1 has no observed contours; re-generate "
                                 "the dataset")
    meta = dict(dataset.metadata, migrated_from_version=dataset.format_version)
    meta.pop("format_version", None)
    return write(output, dataset.arrays(), meta)


__all__ = ["FORMAT_VERSION", "load", "migrate", "write"]
