"""Contraction analysis of learned models: Psi, the spectral barrier, and the certificate.

* :mod:`.barrier`: contraction coordinates, ``Psi``, the spectral barrier and the losses;
* :mod:`.domain`: the certified domain (state box times input box), its sample with faces and
  corners, and its rated input range (:func:`domain_from_data`);
* :mod:`.pairs` and :mod:`.checks`: trajectory pairs over the whole domain, Theorem 1 and the
  input-to-state bound;
* :mod:`.certificate`: :func:`certify` and :class:`Certificate`.

Psi is expressed in normalised states, with time in units of :func:`time_unit`; rates are
reported in 1/s and the input-to-state gains in physical units.
"""

from icndm_mpc.contraction.barrier import (
    contraction_loss,
    input_jacobian_loss,
    jacobians,
    metric_derivative,
    psi,
    spectral_barrier,
    time_unit,
)
from icndm_mpc.contraction.certificate import COORDINATES, Certificate, certify
from icndm_mpc.contraction.checks import IssBound, IssGroup, PairTest
from icndm_mpc.contraction.domain import Domain, domain_from_data, rated_domain, rated_input_box

__all__ = [
    "COORDINATES",
    "Certificate",
    "Domain",
    "IssBound",
    "IssGroup",
    "PairTest",
    "certify",
    "contraction_loss",
    "domain_from_data",
    "input_jacobian_loss",
    "jacobians",
    "metric_derivative",
    "psi",
    "rated_domain",
    "rated_input_box",
    "spectral_barrier",
    "time_unit",
]
