"""Torque, not currents: the learned flux map's torque and references against the datasheet's.

On the saturating truth plant of the motor file (default: the shipped motor):

1. the torque estimate of each model (learned ICNDM ``models/pmsm_icndm``, datasheet
   ``PMSMNominal``, truth) from its steady-state voltage map (``icndm_mpc.control.torque``)
   against the truth's co-energy torque over the current plane: a table and a figure;
2. current references for torque commands (10-100 % of rated torque at low speed, nominal speed
   and the speed limit, i.e. into field weakening) from each model
   (``icndm_mpc.control.references``): the truth's torque at the references alone;
3. the same commands in closed loop: learned references with the ICNDM RTI, datasheet
   references with the nominal RTI and with the PI, truth references with the RTI on the truth
   (the oracle): per operating point the steady-state torque error in % of rated torque,
   current per N m and voltage margin;
4. on GEM's constant-inductance motor (``models/gem_icndm``), the GEM ICNDM's torque and
   references against the datasheet's, alone and in closed loop on gym-electric-motor with
   the RTI (there the two should tie).

Writes ``report.md``, ``metrics.json`` (with ``learned_worst_torque_error_pct`` and
``datasheet_worst_torque_error_pct`` over the same operating points) and figures to
``reports/pmsm_torque/`` (or ``--out``). ``--quick``: 2 torques x 2 speeds, short holds (the
test's run).

Usage: ``python scenarios/pmsm_torque.py [--quick] [--out DIR] [--hold S] [--motor FILE
--model PATH]``. The logic is :mod:`icndm_mpc.campaigns.torque_scenario`, also
``icndm-mpc torque`` of an installed package; this script writes to the checkout's report folder.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc.campaigns import torque_scenario  # noqa: E402

__all__ = ["main", "parse_args"]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    torque_scenario.add_arguments(p, ROOT / "reports" / "pmsm_torque")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return torque_scenario.run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
