"""Options that several ``deepforge`` commands share (one definition, one meaning)."""

from __future__ import annotations

import argparse

from deepforge_ros.control.correction import RISK_RANGE


def risk_option(text: str) -> float:
    """``--risk``: the chance constraint's risk in [1e-4, 0.5], or 0 / ``none``: fixed margin.

    0.0 stands for the spec's fixed margin, as the MPC node's ``risk`` parameter does.
    """
    if text.strip().lower() in ("none", "0", "0.0"):
        return 0.0
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    low, high = RISK_RANGE
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"must be 0 (the fixed margin) or lie in "
                                         f"[{low:g}, {high:g}], got {text}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be at least 0, got {value}")
    return value


def add_lab_arguments(parser: argparse.ArgumentParser) -> None:
    """``--measure-every N`` and ``--lab-delay D``: the simulated lab of a production run."""
    parser.add_argument("--measure-every", type=_non_negative, default=0, metavar="N",
                        help="the lab measures every N-th part's true grain size over field A "
                        "(parts N, 2N, ...; default 0: no lab)")
    parser.add_argument("--lab-delay", type=_non_negative, default=0, metavar="D",
                        help="a part's measurement reaches the controller when D more parts "
                        "are done (default 0)")
