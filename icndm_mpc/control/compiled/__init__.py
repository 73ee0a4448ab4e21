"""The compiled RTI: the whole controller sample as generated C (issue #14).

* :mod:`~icndm_mpc.control.qp`: the RTI's QP per sample as one CasADi Function, sparse (as
  the Python RTI) or condensed (states eliminated);
* :mod:`~icndm_mpc.control.compiled.build`: the C sources (the step template, CasADi's C of the QP
  data and the model, the QP solver: OSQP's generated C, or DAQP compiled from its sources
  for the condensed form, ``qp_solver``) and their cached build;
* :mod:`~icndm_mpc.control.compiled.daqp_source`: DAQP's source distribution (fetched once);
* :mod:`~icndm_mpc.control.compiled.controller`: :class:`CompiledRTIController`, the Python
  controller (one ``ctypes`` call per sample; the RTI's default backend, ``MODEL-rti``);
* :mod:`~icndm_mpc.control.compiled.sqp`: :class:`CompiledSQPController` (``sqp-c``), the same
  machinery iterated to a tolerance: a converged SQP whose fixed point is the NMPC's;
* :mod:`~icndm_mpc.control.compiled.standalone`: a standalone C library with a closed-loop harness
  (``main.c``, ``build.sh``), and ``run``, the ``codegen`` command (its parser is the CLI's);
* :mod:`~icndm_mpc.control.compiled.fmu`: the library (DAQP) and a PMSM current model as FMI
  2.0 co-simulation FMUs, and ``run``, the ``fmu`` command (:mod:`~icndm_mpc.control.compiled
  .fmu_package`: the FMU's variables, wrapper, binary and archive);
* :mod:`~icndm_mpc.control.compiled.backends`: :func:`make_rti`, the RTI of a ``backend``.
"""

from icndm_mpc.control.compiled.backends import make_rti
from icndm_mpc.control.compiled.controller import DEFAULT_FORM, CompiledRTIController
from icndm_mpc.control.compiled.sqp import CompiledSQPController

__all__ = ["CompiledRTIController", "CompiledSQPController", "DEFAULT_FORM", "make_rti"]
