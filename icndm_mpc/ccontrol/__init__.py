"""The compiled RTI: the whole controller sample as generated C (issue #14).

* :mod:`~icndm_mpc.ccontrol.qp`: the RTI's QP per sample as one CasADi Function, sparse (as
  the Python RTI) or condensed (states eliminated);
* :mod:`~icndm_mpc.ccontrol.build`: the C sources (the step template, CasADi's C of the QP
  data and the model, OSQP's generated solver) and their cached build;
* :mod:`~icndm_mpc.ccontrol.controller`: :class:`CompiledRTIController`, the Python controller
  (one ``ctypes`` call per sample);
* :mod:`~icndm_mpc.ccontrol.standalone`: a standalone C library with a closed-loop harness
  (``main.c``, ``build.sh``), and the ``codegen`` command's ``add_parser`` / ``run``.
"""

from icndm_mpc.ccontrol.controller import DEFAULT_FORM, CompiledRTIController
from icndm_mpc.ccontrol.qp import QP_FORMS

__all__ = ["CompiledRTIController", "DEFAULT_FORM", "QP_FORMS"]
