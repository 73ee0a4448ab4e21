"""The compiled library's binary interface: ctypes mirrors of its return codes and messages,
``icndm_rti_settings`` and ``icndm_rti_info`` for given sizes, the layout check against the
header's own numbers (``icndm_rti_layout``), how a library is loaded, and the bound of its
workspace size (``ICNDM_RTI_WORKSPACE_SIZE``)."""

from __future__ import annotations

import ctypes
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ExportError
from icndm_mpc.control.compiled import monitoring
from icndm_mpc.export.codegen import check_library

__all__ = ["CODES", "MESSAGES", "IMPLAUSIBLE", "LAYOUT_VERSION", "DAQP_EXIT_FLAGS",
           "SETTINGS_FIELDS", "CSettings", "info_type", "load_library", "load_private",
           "check_layout", "workspace_bound"]

#: Return codes of ``icndm_rti_step`` (``icndm_rti.h``; checked against the library on load).
CODES = {"OK": 0, "FALLBACK": 1, "BAD_MEASUREMENT": -1, "BAD_REFERENCE": -2,
         "BAD_EXOGENOUS": -3, "SOLVER_ERROR": -4, "BAD_SETTINGS": -5, "BAD_LIMIT": -6,
         "BAD_APPLIED": -7, "IMPLAUSIBLE": -8}
#: Its messages (``icndm_rti_info.message``).
MESSAGES = {"OK": 0, "SOLVER": 1, "INJECTED": 2}
#: Return code of the max_implausible-th implausible measurement in a row.
IMPLAUSIBLE = CODES["IMPLAUSIBLE"]
#: ``ICNDM_RTI_LAYOUT_VERSION`` of the structs mirrored here.
LAYOUT_VERSION = 3
#: DAQP's failure exit flags (its ``constants.h``).
DAQP_EXIT_FLAGS = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
                   -5: "nonconvex", -6: "overdetermined initial working set"}


#: The scalar fields of ``icndm_rti_settings`` (``icndm_rti.h``), in order; then
#: ``current_tightening``, an array of ``horizon`` doubles, and ``exogenous_max``,
#: ``exogenous_step``, arrays of ``n_exogenous`` doubles, then the model monitor's
#: (:func:`~icndm_mpc.control.compiled.monitoring.settings_fields`; :func:`CSettings`).
SETTINGS_FIELDS = [
    ("delay_compensation", ctypes.c_int),
    ("disturbance_estimator", ctypes.c_int),
    ("disturbance_gain", ctypes.c_double),
    ("max_failures", ctypes.c_int),
    ("sqp_iterations", ctypes.c_int),
    ("sqp_tol", ctypes.c_double),
    ("sqp_step_limit", ctypes.c_double),
    ("osqp_eps_abs", ctypes.c_double),
    ("osqp_eps_rel", ctypes.c_double),
    ("osqp_max_iter", ctypes.c_int),
    ("daqp_max_iter", ctypes.c_int),
    ("plausibility_check", ctypes.c_int),
    ("plausibility_factor", ctypes.c_double),
    ("plausibility_margin", ctypes.c_double),
    ("sensor_range", ctypes.c_double),
    ("max_implausible", ctypes.c_int),
    ("plausibility_reach", ctypes.c_double),
]


def CSettings(horizon: int, n_exogenous: int = 1,  # noqa: N802
              n_states: int = 2) -> type[ctypes.Structure]:
    """``icndm_rti_settings`` of ``icndm_rti.h`` for these sizes (a ctypes type)."""

    class _CSettings(ctypes.Structure):
        _fields_ = [*SETTINGS_FIELDS, ("current_tightening", ctypes.c_double * horizon),
                    ("exogenous_max", ctypes.c_double * n_exogenous),
                    ("exogenous_step", ctypes.c_double * n_exogenous),
                    *monitoring.settings_fields(n_states, n_exogenous, horizon)]

    return _CSettings


def info_type(nx: int, horizon: int) -> type[ctypes.Structure]:
    """``icndm_rti_info`` of ``icndm_rti.h`` for these sizes."""

    class CInfo(ctypes.Structure):
        _fields_ = [
            ("status", ctypes.c_int),
            ("qp_status", ctypes.c_int),
            ("iterations", ctypes.c_int),
            ("message", ctypes.c_int),
            ("failures", ctypes.c_int),
            ("qps", ctypes.c_int),
            ("converged", ctypes.c_int),
            ("step", ctypes.c_double),
            ("disturbance", ctypes.c_double * nx),
            ("x0", ctypes.c_double * nx),
            ("x_pred", ctypes.c_double * (nx * horizon)),
            ("t_qp_data", ctypes.c_double),
            ("t_qp", ctypes.c_double),
            ("implausible", ctypes.c_int),
            ("implausible_run", ctypes.c_int),
            ("implausible_total", ctypes.c_int),
            ("have_prediction", ctypes.c_int),
            ("predicted", ctypes.c_double * nx),
            ("reanchored", ctypes.c_int),
            ("reanchor_total", ctypes.c_int),
            ("exogenous_implausible", ctypes.c_int),
            ("exogenous_implausible_total", ctypes.c_int),
            *monitoring.info_fields(),
            ("applied_implausible", ctypes.c_int),
            ("reference_clipped", ctypes.c_int),
            ("recovered", ctypes.c_int),
        ]

    return CInfo


_LOADED: dict[str, ctypes.CDLL] = {}


def load_library(library: Path) -> ctypes.CDLL:
    """The library, loaded once per process (its controllers' state is their workspaces)."""
    key = str(Path(library).resolve())
    if key not in _LOADED:
        _LOADED[key] = ctypes.CDLL(key)
    return _LOADED[key]


def check_layout(lib: ctypes.CDLL, nx: int, nu: int, ne: int, horizon: int,
                 daqp: bool) -> int:
    """Compare the library's ``icndm_rti_layout`` with the ctypes mirrors here; returns
    ``ICNDM_RTI_WORKSPACE_SIZE``.

    Raises
    ------
    ExportError
        On any difference (a library generated by another version of this package).
    """
    n = 26
    buf = (ctypes.c_int * n)()
    if not hasattr(lib, "icndm_rti_layout"):  # another library under the cache's name
        raise ExportError(f"compiled controller {getattr(lib, '_name', '')}: expected a library "
                          "of icndm-mpc (with icndm_rti_layout), got another; delete it to "
                          "rebuild")
    lib.icndm_rti_layout.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.icndm_rti_layout.restype = ctypes.c_int
    got_n = lib.icndm_rti_layout(ctypes.addressof(buf), n)
    got = list(buf)
    want = [LAYOUT_VERSION, ctypes.sizeof(CSettings(horizon, ne, nx)),
            ctypes.sizeof(info_type(nx, horizon)), got[3], nx, nu, ne, horizon, int(daqp),
            *CODES.values(), *MESSAGES.values(), *monitoring.FLAGS.values(),
            ctypes.sizeof(monitoring.stats_type(horizon))]
    names = ["layout version", "sizeof(icndm_rti_settings)", "sizeof(icndm_rti_info)",
             "workspace size", "NX", "NU", "NE", "N", "ICNDM_RTI_DAQP",
             *(f"ICNDM_RTI_{k}" for k in CODES), *(f"ICNDM_RTI_MSG_{k}" for k in MESSAGES),
             *(f"ICNDM_RTI_MSG_{k}" for k in monitoring.FLAGS),
             "sizeof(icndm_rti_monitor_stats)"]
    bad = [f"{nm}: expected {w}, got {g}" for nm, w, g in zip(names, want, got, strict=True)
           if w != g]
    if got_n != n or bad or got[3] <= 0:
        raise ExportError(f"compiled controller: its layout differs from the ctypes mirrors "
                          f"({'; '.join(bad) or f'{got_n} values, workspace {got[3]}'})")
    return got[3]


def load_private(library: Path) -> ctypes.CDLL:
    """Load a private copy of ``library`` (an OSQP build: its generated solver is global to
    the copy)."""
    fd, tmp = tempfile.mkstemp(suffix=".so", prefix="rtic_", dir=library.parent)
    os.close(fd)
    try:
        shutil.copyfile(library, tmp)
        if not check_library(library, tmp):  # the copy is what runs: it must be what was built
            raise ExportError(f"{library}: does not match the SHA-256 stored at build time; "
                              "not loaded (delete it to rebuild)")
        return ctypes.CDLL(tmp)
    finally:
        os.unlink(tmp)  # the mapping stays valid; nothing is left on disk


def workspace_bound(sizes: dict[str, Any]) -> int:
    """``ICNDM_RTI_WORKSPACE_SIZE``: bytes that hold ``icr_state`` (``icndm_rti_internal.h``)
    for these sizes (the header's ``@...@`` values).

    Every array counted at the size of a real (8 bytes, 4 in single precision) an entry,
    ints at 4 and CasADi's integer work vectors at 8, plus 1 kB for the scalars, padding and
    DAQP's three structs (about 550 bytes with 8-byte pointers): a bound, which
    ``icndm_rti.c`` checks with a static assertion when it compiles on each target (a layout
    that outgrew it stops the build), rounded up to 64 bytes.
    """
    nz, nc, n = int(sizes["NZ"]), int(sizes["NCON"]), int(sizes["N"])
    nx, nu, ne = int(sizes["NX"]), int(sizes["NU"]), int(sizes["NE"])
    nuh, nxh, cond = nu * n, nx * n, int(sizes["CONDENSED"])
    real = 4 if int(sizes.get("SINGLE", 0)) else 8
    reals = (
        (20 + n + 2 * ne)  # the settings
        + 3 * nu + 3 * nx + 2 * ne + n + 2 * nuh + nz + nc + nxh  # closed-loop state, warm start
        + max(int(sizes["NNZ_P"]), 1) + int(sizes["NNZ_A"]) + 3 * nc + 2 * nz
        + (nxh * nuh + 2 * nxh if cond else 3)  # icr_qp's outputs
        + sum(max(int(sizes[k]), 1) for k in ("QP_SZ_W", "F_SZ_W"))
        + monitoring.monitor_reals(nx, ne, n))  # the model monitor's
    wide = sum(max(int(sizes[k]), 1) for k in ("QP_SZ_IW", "F_SZ_IW"))
    ints = 0
    if int(sizes["DAQP"]):
        ms = int(sizes["DQ_MS"])
        nud, ng = max(nz - ms, 1), max(nc - ms, 1)
        reals += (nud * nud + 2 * max(ms, 1) + nz  # the adapter's
                  + ng * nz + nz + 3 * nc  # DAQP's M, v, d, scaling
                  + 5 * (nz + 1) + (nz + 1) * (nz + 2) // 2 + 2 * nz)
        ints += nc + (nz + 1) + nz  # sense, WS, prox_mask
    total = real * reals + 8 * wide + 4 * ints + 1024
    return -(-total // 64) * 64
