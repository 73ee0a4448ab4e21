"""Torque, not currents: the learned flux map's torque and references against the datasheet's.

The torque scenario of :mod:`icndm_mpc.campaigns.torque_scenario` (what it runs and writes is
described there; also ``icndm-mpc torque`` of an installed package), writing to the checkout's
``reports/pmsm_torque/`` by default.

Usage: ``python scenarios/pmsm_torque.py [--quick] [--out DIR] [--hold S] [--motor FILE
--model PATH] [--quiet]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import run_reporting  # noqa: E402
from icndm_mpc.campaigns import torque_scenario  # noqa: E402

__all__ = ["main", "parse_args"]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    torque_scenario.add_arguments(p, ROOT / "reports" / "pmsm_torque")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """The scenario; a refusal or an OS error is one line on stderr, exit 2."""
    return run_reporting(f"{Path(__file__).name}", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    return torque_scenario.run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
