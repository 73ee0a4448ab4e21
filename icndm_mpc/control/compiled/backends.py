"""The RTI of a settings file's ``backend``: the compiled sample or the Python reference.

Above both (:mod:`~icndm_mpc.control.rti` and the compiled controller), so that neither
imports the other.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.compiled.controller import CompiledRTIController
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings

__all__ = ["make_rti"]


def make_rti(model: Any, settings: RTISettings, u_max: float, i_max: float,
             card: Mapping[str, Any] | None = None) -> Any:
    """The RTI controller of ``settings.backend`` (:data:`BACKENDS`).

    ``"c"``: :class:`~icndm_mpc.control.compiled.CompiledRTIController` in ``settings.qp_form``
    (generated, compiled and cached on first use); ``"python"``: :class:`RTIController`.
    Same settings, limits and model card (``current_tightening``) for both.

    Raises
    ------
    ConfigError
        If ``settings`` is not :class:`RTISettings` (or as the controllers raise).
    """
    if not isinstance(settings, RTISettings):
        raise ConfigError(f"settings: expected RTISettings, got {type(settings).__name__}")
    if settings.backend == "python":
        return RTIController(model, settings, u_max, i_max, card)
    return CompiledRTIController(model, settings, u_max, i_max, form=settings.qp_form,
                                 card=card)
