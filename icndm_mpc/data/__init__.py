"""Trajectory datasets: the in-memory dataset, its file format, splits, simulation, imports.

One concept per module: :mod:`~icndm_mpc.data.dataset` (:class:`Dataset` and its
:class:`Normalization`), :mod:`~icndm_mpc.data.files` (the ``.npz`` + ``.json`` format),
:mod:`~icndm_mpc.data.simulate` (:func:`split`, :func:`simulate_dataset`) and
:mod:`~icndm_mpc.data.measurements` (measured CSV or column files into a dataset). The names
below are importable from ``icndm_mpc.data``.
"""

from icndm_mpc.data.dataset import Dataset, Normalization
from icndm_mpc.data.files import FORMAT_TAG, FORMAT_VERSION, load_dataset, save_dataset
from icndm_mpc.data.simulate import Excitation, simulate_dataset, split, split_fractions

__all__ = [
    "Dataset",
    "Normalization",
    "FORMAT_VERSION",
    "FORMAT_TAG",
    "Excitation",
    "save_dataset",
    "load_dataset",
    "split",
    "split_fractions",
    "simulate_dataset",
]
