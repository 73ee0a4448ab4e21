"""Controller interface shared by the NMPC, the RTI and the PI."""

from __future__ import annotations

import tomllib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import resolve
from icndm_mpc._core.validate import from_mapping

__all__ = ["unnest", "Action", "Controller", "ControllerWrapper", "STATUSES", "SampleContext",
           "load_settings"]

#: Per-step solver status: ``ok`` solved, ``fallback`` a flagged substitute was applied,
#: ``failed`` nothing usable (only reported just before :class:`SolverError` is raised).
STATUSES = ("ok", "fallback", "failed")

S = TypeVar("S")


@dataclass(frozen=True)
class Action:
    """What a controller returns for one sample.

    Attributes
    ----------
    u
        The input to apply (for the PMSM: ``[v_d, v_q]`` in V), float64, shape (m,).
    status
        One of :data:`STATUSES`.
    iterations
        Solver iterations spent on this sample (0 for the PI).
    compute_time_s
        Wall-clock time of the step in seconds (``time.perf_counter``).
    info
        Free-form diagnostics (predicted trajectory, cost, solver message).
    """

    u: np.ndarray
    status: str = "ok"
    iterations: int = 0
    compute_time_s: float = 0.0
    info: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ConfigError(f"Action.status: expected one of {STATUSES}, got {self.status!r}")


@dataclass(frozen=True)
class SampleContext:
    """What the drive knows this sample besides the measured state (all optional).

    Attributes
    ----------
    u_max
        Voltage-circle radius available this sample in V, from the measured DC-link voltage
        (``u_dc / sqrt(3)``); ``None``: the nominal limit the controller was built with.
    applied
        The voltage (m,) that acted on the plant during the last sample, as the plant reports
        it (after its inverter's clipping and delay); ``None``: assume the commands acted as
        issued.
    """

    u_max: float | None = None
    applied: np.ndarray | None = None


class Controller(ABC):
    """``reset()`` then ``step(measurement, reference, exogenous, context) -> Action`` every sample.

    Every controller states the sample time ``ts`` (s) and the computation delay
    ``delay_steps`` (samples) that it assumes, so that the closed loop can compare them with
    the plant's.
    """

    name: str = "controller"
    ts: float
    delay_steps: int

    @abstractmethod
    def reset(self) -> None:
        """Forget all internal state (integrators, warm starts, disturbance estimates)."""

    @abstractmethod
    def step(
        self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
        context: SampleContext | None = None,
    ) -> Action:
        """Compute the input for this sample.

        Parameters
        ----------
        measurement
            Measured state (PMSM: ``[i_d, i_q]`` in A).
        reference
            Reference for the state (PMSM: ``[i_d*, i_q*]`` in A).
        exogenous
            Measured exogenous inputs (PMSM: ``[omega_e]`` in rad/s).
        context
            The measured DC-link limit and the applied voltage of the last sample, when the
            plant reports them (:class:`SampleContext`).
        """


class ControllerWrapper(Controller):
    """A controller around another (fault injection, probes, timers): name, settings, ``ts``,
    ``delay_steps``, :meth:`reset` and :meth:`step` are the inner controller's; a subclass
    overrides what it observes or injects and calls ``super()``."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.settings = getattr(inner, "settings", None)

    @property
    def ts(self) -> float:
        """The wrapped controller's sample time."""
        return self.inner.ts

    @property
    def delay_steps(self) -> int:
        """The wrapped controller's computation delay."""
        return self.inner.delay_steps

    def reset(self) -> None:
        self.inner.reset()

    def step(
        self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
        context: SampleContext | None = None,
    ) -> Action:
        return self.inner.step(measurement, reference, exogenous, context)


def load_settings(cls: type[S], path: str | Path, section: str | None = None) -> S:
    """Read a frozen settings dataclass from a TOML file, rejecting unknown keys.

    Parameters
    ----------
    cls
        The settings dataclass.
    path
        TOML file.
    section
        Table to read (``None``: the whole file).

    Raises
    ------
    ConfigError
        On a missing file, invalid TOML, an empty file, a missing section or unknown keys.
    """
    path = resolve(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: expected a TOML settings file, found nothing") from exc
    except (IsADirectoryError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: expected a UTF-8 TOML settings file, got {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: expected valid TOML, got a parse error: {exc}") from exc
    where = str(path)
    if not data:
        raise ConfigError(f"{path}: expected settings, got an empty file (every value would "
                          "silently be the default; write the keys you mean, e.g. start from "
                          "a copy of the shipped controllers/*.toml)")
    if section is not None:
        if section not in data:
            raise ConfigError(f"{path}: expected a [{section}] table, found {sorted(data)}")
        data, where = data[section], f"{path} [{section}]"
    tables = getattr(cls, "TABLES", None)
    if tables:
        data = unnest(cls, data, tables, where)
    return from_mapping(cls, data, where)


def unnest(cls: type, data: Any, tables: Any, where: str) -> dict[str, Any]:
    """The flat keys of a settings file nested by concern (``tables``: table -> its keys).

    Raises
    ------
    ConfigError
        Naming each key outside its table and the table it belongs in (a flat file of before
        the nesting: every key and its new place), a table that is not one of ``tables``, or
        an unknown key with the keys its table takes.
    """
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    home = {k: t for t, keys in tables.items() for k in keys}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table of settings, got {type(data).__name__}")
    outside = [k for k, v in data.items() if k not in tables or not isinstance(v, dict)]
    if outside:
        moved = [f"{k} -> [{home[k]}]" for k in outside if k in home]
        other = [k for k in outside if k not in home]
        raise ConfigError(
            f"{where}: expected every key in its table ({', '.join(f'[{t}]' for t in tables)}),"
            f" got keys outside them: " + ", ".join(moved)
            + (f"{'; ' if moved else ''}unknown {other}" if other else ""))
    flat: dict[str, Any] = {}
    for table, sub in data.items():  # every value a table (checked above)
        for key, value in sub.items():
            if key not in names:
                raise ConfigError(f"{where} [{table}]: unknown key {key!r}; expected one of "
                                  f"{sorted(names & set(tables[table]))}")
            if home[key] != table:
                raise ConfigError(f"{where} [{table}]: expected {key} in [{home[key]}], got it "
                                  f"in [{table}]")
            flat[key] = value
    return flat
