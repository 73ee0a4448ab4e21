"""Torque in a drive engineer's terms: a model's flux map, its reference table and their plots.

Shared by ``icndm-mpc references`` and ``scenarios/pmsm_torque.py``: the model of a name
(``nominal``: the motor file's datasheet model, ``truth``: its saturating truth, else a trained
or exported model), its :class:`~icndm_mpc.control.torque.ModelFluxMap`, the
:class:`~icndm_mpc.control.references.ReferenceLUT` over torque and speed, and the figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import resolve
from icndm_mpc.control.references import MODES, ReferenceGenerator, ReferenceLUT, reference_lut
from icndm_mpc.control.settings import ReferenceSettings
from icndm_mpc.control.torque import model_flux_map, rated_torque
from icndm_mpc.plants.pmsm import PMSMParams, nominal_flux_linkage

__all__ = ["PHYSICS_MODELS", "write_references", "nameplate_torque", "torque_axis",
           "interpolation_error", "load_named_model", "motor_lut", "gen_rated",
           "plot_references", "plot_torque_error", "datasheet_rated"]

#: Model names that need no file: the motor file's datasheet and truth models.
PHYSICS_MODELS = ("nominal", "truth")


def load_named_model(name: str, params: PMSMParams) -> Any:
    """The prediction model ``name``: ``nominal`` (``PMSMNominal(params)``), ``truth``
    (``PMSMTruth(params)``), or a path (an exported ``.casadi`` file or a checkpoint folder;
    a shipped name such as ``models/pmsm_icndm`` is found from any directory)."""
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMTruth

    if name == "nominal":
        return to_casadi(PMSMNominal(params))
    if name == "truth":
        return to_casadi(PMSMTruth(params))
    from icndm_mpc.campaigns.registry import user_model

    path = resolve(name)
    if not path.exists():
        raise ConfigError(f"MODEL: expected {' or '.join(PHYSICS_MODELS)} or a model path, got "
                          f"no such path {name}")
    return user_model(path)


def nameplate_torque(motor: Any) -> tuple[float, str]:
    """The rated torque errors are stated against, and where it comes from: the motor file's
    ``t_nom``, else its simulated truth's MTPA torque at ``i_nom``."""
    if getattr(motor, "t_nom", None) is not None:
        return float(motor.t_nom), f"the nameplate's t_nom of motor {motor.name}"
    return rated_torque(motor.params), (f"motor {getattr(motor, 'name', '')} has no t_nom: the "
                                        "truth's MTPA torque at i_nom")


def torque_axis(text: str | float, rated: float) -> float:
    """The torque axis' top in N m from ``text``: a number of N m, or ``P%`` of ``rated``.

    Raises
    ------
    ConfigError
        On anything else, or a top that is not positive.
    """
    raw = str(text).strip()
    try:
        value = float(raw[:-1]) * rated / 100.0 if raw.endswith("%") else float(raw)
    except ValueError:
        raise ConfigError(f"torque axis: expected N m or P% of the rated torque {rated:.4g} N m, "
                          f"got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ConfigError(f"torque axis: expected a top above 0 N m, got {text!r}")
    return value


def motor_lut(model: Any, params: PMSMParams, torques: int = 21, speeds: int = 17,
              settings: ReferenceSettings | None = None, source: str = "", grid: int = 61,
              rated: float | None = None, torque_max: float | None = None,
              speed_max: float | None = None) -> tuple[ReferenceLUT, ReferenceGenerator]:
    """The reference table of ``model`` for the motor ``params``: ``torques`` commands from
    ``-torque_max`` to ``torque_max`` N m (default 1.5 x ``rated``, itself by default the
    model's own rated torque, its MTPA torque at ``i_nom``) and ``speeds`` speeds from 0 to
    ``speed_max`` rpm (default and at most ``n_max``), the model's torque read from a ``grid``
    x ``grid`` flux map; with its generator (for the plots).

    Raises
    ------
    ConfigError
        On a ``speed_max`` above the motor's ``n_max`` or not above 0.
    """
    fmap = model_flux_map(model, params, points=grid)
    gen = ReferenceGenerator(fmap, params, settings)
    rated = gen_rated(gen, params) if rated is None else float(rated)
    top = 1.5 * rated if torque_max is None else float(torque_max)
    n_top = params.n_max if speed_max is None else float(speed_max)
    if not 0.0 < n_top <= params.n_max:
        raise ConfigError(f"speed axis: expected a top speed in (0, n_max = {params.n_max:g}] "
                          f"rpm, got {n_top:g} rpm")
    lut = reference_lut(gen, np.linspace(-top, top, torques), np.linspace(0.0, n_top, speeds),
                        {"model": source, "rated_torque_Nm": rated, "motor": params.to_dict()})
    return lut, gen


def interpolation_error(lut: ReferenceLUT, gen: ReferenceGenerator, rated: float) -> dict:
    """What reading the table adds, in % of ``rated``: the model's torque at the looked-up
    currents against the command, at the centre of every cell whose four corners the generator
    reached (MTPA or field weakening), beside the generator's own error there.

    ``max_error_pct_rated`` is the lookup as it is used (with its torque correction,
    :meth:`~icndm_mpc.control.references.ReferenceLUT.lookup`), ``bilinear_max_error_pct_rated``
    the bilinear read alone; ``max_excess_current_pct`` is how much more current (% of
    ``i_max``) the looked-up reference takes than the generator's own at the same point (what
    the correction costs off the optimal path), ``max_voltage_pct_limit`` its steady-state
    voltage in % of the generator's voltage limit."""
    ok = np.isin(lut.mode, [MODES.index("mtpa"), MODES.index("field weakening")])
    inner = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
    a, b = np.nonzero(inner)
    t = 0.5 * (lut.torque_Nm[:-1] + lut.torque_Nm[1:])[a]
    n = 0.5 * (lut.speed_rpm[:-1] + lut.speed_rpm[1:])[b]
    if t.size == 0:
        return {"cells": 0, "max_error_pct_rated": 0.0, "bilinear_max_error_pct_rated": 0.0,
                "generator_max_error_pct_rated": 0.0, "max_excess_current_pct": 0.0,
                "max_voltage_pct_limit": 0.0, "worst_at": None}

    def error(read: Any) -> np.ndarray:
        return 100.0 * np.abs(np.asarray(gen.fmap.torque(read.i_d, read.i_q), float) - t) / rated

    read = lut.lookup(t, n)  # all centres at once: one interpolation, one flux-map call
    err = error(read)
    direct = [gen.reference(tk, gen.params.rpm_to_omega_e(nk)) for tk, nk in zip(t, n, strict=True)]
    excess = np.hypot(read.i_d, read.i_q) - np.array([np.hypot(r.i_d, r.i_q) for r in direct])
    volt = np.hypot(*gen.fmap.steady_state_voltage(read.i_d, read.i_q,
                                                   gen.params.rpm_to_omega_e(n)))
    j = int(np.argmax(err))
    return {"cells": int(t.size), "max_error_pct_rated": float(err[j]),
            "bilinear_max_error_pct_rated": float(np.max(error(lut.lookup(t, n, correct=False)))),
            "generator_max_error_pct_rated": float(100.0 * np.max(np.abs(
                np.array([r.torque for r in direct]) - t)) / rated),
            "max_excess_current_pct": float(100.0 * max(0.0, excess.max()) / gen.params.i_max),
            "max_voltage_pct_limit": float(100.0 * volt.max() / gen.u_lim),
            "corrected": int(read.corrected.sum()),
            "worst_at": {"torque_Nm": float(t[j]), "speed_rpm": float(n[j])}}


def gen_rated(gen: ReferenceGenerator, params: PMSMParams) -> float:
    """The generator's model's rated torque: its largest torque on ``|i| = i_nom``."""
    from icndm_mpc.control.torque import max_torque_on_circle

    return max_torque_on_circle(gen.fmap.torque, params.i_nom)[0]


def plot_references(lut: ReferenceLUT, gen: ReferenceGenerator, params: PMSMParams,
                    path: str | Path, speeds_rpm: tuple[float, ...] | None = None) -> Path:
    """Current plane (constant-torque contours of the model, current circle, voltage
    ellipses and the references at a few speeds, MTPA at standstill) and the torque-speed
    envelope, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.2))
    lim = params.i_max * 1.05
    g = np.linspace(-lim, lim, 161)
    gd, gq = np.meshgrid(g, g, indexing="ij")
    cs = ax.contour(gd, gq, gen.fmap.torque(gd, gq), levels=12, colors="0.75", linewidths=0.6)
    ax.clabel(cs, fontsize=6, fmt="%.0f")
    t = np.linspace(0, 2 * np.pi, 361)
    ax.plot(params.i_max * np.cos(t), params.i_max * np.sin(t), "k-", lw=1, label="i_max")
    speeds = speeds_rpm or tuple(np.linspace(0, params.n_max, 5)[1:])
    for n in speeds:
        w = params.rpm_to_omega_e(n)
        ax.contour(gd, gq, np.hypot(*gen.fmap.steady_state_voltage(gd, gq, w)),
                   levels=[gen.u_lim], linewidths=0.8, linestyles="--")
        b = int(np.argmin(np.abs(lut.speed_rpm - n)))
        ax.plot(lut.i_d[:, b], lut.i_q[:, b], ".-", ms=3,
                label=f"references {lut.speed_rpm[b]:.0f} rpm")
    ax.plot(lut.i_d[:, 0], lut.i_q[:, 0], "k.-", ms=3, label="MTPA (0 rpm)")
    ax.set(xlabel="i_d [A]", ylabel="i_q [A]", aspect="equal",
           title="model torque [N m], voltage limit (dashed) and references")
    ax.legend(fontsize=7, loc="lower left")
    bx.plot(lut.speed_rpm, lut.max_torque_Nm, "k-", label="envelope (model, margins)")
    for m, name in enumerate(MODES):
        sel = (lut.mode == m) & (lut.torque_Nm[:, None] >= 0)
        if sel.any():
            bx.plot(np.broadcast_to(lut.speed_rpm, lut.mode.shape)[sel],
                    np.broadcast_to(lut.torque_Nm[:, None], lut.mode.shape)[sel], "o", ms=3,
                    label=name)
    bx.set(xlabel="speed [rpm]", ylabel="torque [N m]", title="torque-speed envelope, modes")
    bx.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_torque_error(fmaps: dict[str, Any], params: PMSMParams, rated: float,
                      path: str | Path) -> Path:
    """The torque error of each map against the truth over the current plane, in % of rated
    torque (one panel per map)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from icndm_mpc.plants.pmsm import electromagnetic_torque

    path = Path(path)
    g = np.linspace(-params.i_max, params.i_max, 121)
    gd, gq = np.meshgrid(g, g, indexing="ij")
    inside = np.hypot(gd, gq) <= params.i_max
    truth = electromagnetic_torque(gd, gq, params)
    fig, axes = plt.subplots(1, len(fmaps), figsize=(5.5 * len(fmaps), 4.8), squeeze=False)
    for ax, (name, fmap) in zip(axes[0], fmaps.items(), strict=True):
        err = np.where(inside, 100.0 * (fmap.torque(gd, gq) - truth) / rated, np.nan)
        vmax = max(1.0, float(np.nanmax(np.abs(err))))
        im = ax.pcolormesh(gd, gq, err, cmap="RdBu_r", vmin=-vmax, vmax=vmax, shading="auto")
        fig.colorbar(im, ax=ax, label="% of rated torque")
        ax.set(xlabel="i_d [A]", ylabel="i_q [A]", aspect="equal",
               title=f"{name}: torque error vs truth")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def datasheet_rated(params: PMSMParams) -> float:
    """The datasheet model's rated torque (MTPA torque at ``i_nom``)."""
    return rated_torque(params, nominal_flux_linkage)


def write_references(name: str, motor: Any, out: str | Path, torques: int = 21,
                     speeds: int = 17, grid: int = 61, voltage_margin: float = 0.9,
                     torque_max: str | float = "150%", speed_max: float | None = None) -> str:
    """The ``references`` command: the look-up table of the model ``name``
    (:func:`load_named_model`) for ``motor`` (a :class:`~icndm_mpc.plants.motor.Motor`), its
    torque axis up to ``torque_max`` (N m, or ``P%`` of the nameplate torque,
    :func:`nameplate_torque`) and its speed axis up to ``speed_max`` rpm (default ``n_max``),
    written to ``out`` (``.npz``) with its plot beside it; returns the summary line, with what
    the interpolation adds (:func:`interpolation_error`)."""
    params = motor.params
    settings = ReferenceSettings(voltage_margin=voltage_margin)
    model = load_named_model(name, params)
    rated, where = nameplate_torque(motor)
    lut, gen = motor_lut(model, params, torques, speeds, settings, name, grid=grid, rated=rated,
                         torque_max=torque_axis(torque_max, rated), speed_max=speed_max)
    lut.meta["rated_torque_source"] = where
    interp = interpolation_error(lut, gen, rated)
    lut.meta["interpolation"] = interp
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lut.save(out)
    png = plot_references(lut, gen, params, out.with_suffix(".png"))
    reached = np.isin(lut.mode, [MODES.index("mtpa"), MODES.index("field weakening")])
    return (f"{out}: {lut.i_d.size} references ({int(reached.sum())} reached, the rest at the "
            f"limits), torque axis +-{lut.torque_Nm[-1]:.4g} N m, speeds 0-"
            f"{lut.speed_rpm[-1]:.0f} rpm; rated torque {rated:.4g} N m ({where}); "
            f"the lookup adds at most {interp['max_error_pct_rated']:.3f} % of rated at the "
            f"centres of {interp['cells']} reached cells (bilinear alone "
            f"{interp['bilinear_max_error_pct_rated']:.3f} %, the generator alone "
            f"{interp['generator_max_error_pct_rated']:.3f} %; its torque correction takes at "
            f"most {interp['max_excess_current_pct']:.3f} % of i_max more current than the "
            f"generator, at up to {interp['max_voltage_pct_limit']:.1f} % of the voltage "
            f"limit); plot {png}")
