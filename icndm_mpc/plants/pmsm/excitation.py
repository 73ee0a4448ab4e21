"""Closed-loop excitation of the PMSM for training data: random speed profiles, feasible
current references and voltage dither (:func:`excitation_draws`), and one discrete PI loop with
feed-forward-priority voltage limit (:func:`pi_excitation`) around any motor: the simulated
PMSM (:func:`excite`) or gym-electric-motor's (:func:`icndm_mpc.plants.gem.gem_excite`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import positive
from icndm_mpc.plants.pmsm.flux import steady_state_voltage
from icndm_mpc.plants.pmsm.inverter import Inverter, terminal_voltage
from icndm_mpc.plants.pmsm.models import PMSMBase, PMSMNominal, PMSMTruth, motor_state
from icndm_mpc.plants.pmsm.params import SHIPPED, PMSMParams, scaled_default
from icndm_mpc.plants.pmsm.plant import project_to_circle

__all__ = ["DITHER_FRACTION", "MotorStep", "check_counts", "dither_amplitude",
           "excitation_draws", "excite", "inverter_headroom", "limit_priority", "pi_excitation"]

#: Largest voltage-dither amplitude in V on the shipped motor (300 V DC link); another motor
#: gets it scaled by its voltage circle (:func:`dither_amplitude`), the same fraction of
#: ``u_max`` (:data:`DITHER_FRACTION`, 4.6 %).
DITHER_V_SHIPPED = 8.0
_U_MAX_SHIPPED = SHIPPED["u_dc"] / np.sqrt(3.0)
DITHER_FRACTION = DITHER_V_SHIPPED / _U_MAX_SHIPPED


def dither_amplitude(p: PMSMParams) -> float:
    """Largest dither amplitude in V of motor ``p``: :data:`DITHER_FRACTION` of its ``u_max``,
    computed so that the shipped motor gets exactly 8 V (its datasets stay the same bytes)."""
    return scaled_default(DITHER_V_SHIPPED, p.u_max, _U_MAX_SHIPPED)


def _holds(rng: np.random.Generator, n_steps: int, min_hold: int, max_hold: int) -> list[int]:
    """Start indices of random hold segments covering ``[0, n_steps)``."""
    starts, k = [], 0
    while k < n_steps:
        starts.append(k)
        k += int(rng.integers(min_hold, max_hold + 1))
    return starts


#: With ``rated`` draws (:func:`excitation_draws`) the uniform speed draws span this multiple
#: of ``n_max`` and are clipped to it: a fifth of them sit at ``n_max`` exactly, so that a
#: few dozen trajectories reach the rated speed in both directions (a uniform draw up to
#: ``n_max`` comes near it only by chance), with the same number of draws from the generator.
RATED_SPEED_SPAN = 1.25

#: Largest current reference as a share of ``i_max``: the rated region (``rated`` draws), or
#: the margin of the earlier excitation (kept by gym-electric-motor's data, whose shipped model
#: was trained on it).
REFERENCE_REACH = {True: 1.0, False: 0.95}


def _speed_profile(rng: np.random.Generator, n_steps: int, p: PMSMParams,
                   rated: bool = False) -> np.ndarray:
    """One electrical-speed profile (T,) in rad/s: constant, ramp, steps or near-nominal."""
    span = RATED_SPEED_SPAN if rated else 1.0

    def draw() -> float:
        if rng.random() < 0.4:  # much of the time near nominal speed
            n = p.n_nom * rng.uniform(0.85, 1.12)
        else:
            n = p.n_max * rng.uniform(0.0, span)
        n = min(n, p.n_max)
        return -n if rng.random() < 0.2 else n

    kind = rng.choice(4, p=[0.3, 0.3, 0.25, 0.15])
    if kind == 0:  # constant
        n = np.full(n_steps, draw())
    elif kind == 1:  # ramp between two speeds over a random window
        a, b = draw(), draw()
        k0, k1 = np.sort(rng.integers(0, n_steps + 1, size=2))
        t = np.arange(n_steps)
        n = a + (b - a) * np.clip((t - k0) / max(k1 - k0, 1), 0.0, 1.0)
    elif kind == 2:  # steps
        n = np.empty(n_steps)
        bounds = np.sort(rng.integers(1, max(n_steps, 2), size=int(rng.integers(1, 4))))
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n_steps], strict=True):
            n[lo:hi] = draw()
    else:  # nominal speed with a slow ripple
        n = p.n_nom * (1.0 + 0.05 * np.sin(2 * np.pi * np.arange(n_steps) / max(n_steps, 1)
                                           * rng.uniform(0.5, 3.0) + rng.uniform(0, 2 * np.pi)))
    return p.rpm_to_omega_e(n)


def _reference(rng: np.random.Generator, motor: PMSMBase, omega_e: float,
               n_cand: int = 48, reach: float = 0.95, headroom: float = 0.0) -> np.ndarray:
    """A current reference (2,) in the disk ``|i| <= reach i_max`` whose steady-state voltage
    at speed ``omega_e`` plus ``headroom`` (V) fits in 95 % of the circle (the one needing
    the least voltage if none of ``n_cand`` candidates does). At high speed this is field
    weakening: the feasible set shrinks around ``i_d = -psi_p / L_d``."""
    p = motor.motor_params
    r = reach * p.i_max * np.sqrt(rng.uniform(0.0, 1.0, n_cand))
    phi = rng.uniform(0.0, 2 * np.pi, n_cand)
    cand = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    # bias towards the motor's operating half-plane i_d <= 0
    flip = rng.random(n_cand) < 0.6
    cand[flip, 0] = -np.abs(cand[flip, 0])
    v_d, v_q = steady_state_voltage(cand[:, 0], cand[:, 1], omega_e, p, motor.flux_map)
    vol = (np.hypot(v_d, v_q) + headroom) / p.u_max
    ok = np.flatnonzero(vol <= 0.95)
    return cand[ok[0]] if ok.size else cand[int(np.argmin(vol))]


def limit_priority(
    v_ff: np.ndarray, v_pi: np.ndarray, u_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(v_ff + a v_pi, a)`` with the largest ``a`` in [0, 1] that fits in the circle.

    Keeping the back-EMF feed-forward and shortening only the PI part keeps the direction of
    the flux correction; an angle-preserving clip of the sum loses control at high speed (and
    lets ``i_d`` run far past ``i_max``). Feed-forwards outside the circle are projected onto it.

    Parameters
    ----------
    v_ff, v_pi
        Feed-forward and PI voltages (B, 2) in V.
    u_max
        Radius of the voltage circle in V.
    """
    ff = project_to_circle(v_ff, u_max)
    fd = np.sum(ff * v_pi, axis=1)
    dd = np.sum(v_pi * v_pi, axis=1)
    c = np.sum(ff * ff, axis=1) - u_max**2  # <= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        a = (-fd + np.sqrt(np.maximum(fd * fd - dd * c, 0.0))) / dd
    a = np.where(dd > 0, np.clip(a, 0.0, 1.0), 1.0)
    # the recorded voltage must satisfy the inverter's limit exactly (rounding)
    return project_to_circle(ff + a[:, None] * v_pi, u_max), a


def excitation_draws(
    rng: np.random.Generator, motor: PMSMBase, n: int, t_len: int, rated: bool = False,
    headroom: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The random parts of :func:`excite`, drawn in a fixed order from ``rng``.

    Returns speed profiles (n, T) in rad/s, current references (n, T, 2) in A (each feasible
    until the next one has been reached), voltage dither (n, T, 2) in V (amplitude up to
    :func:`dither_amplitude`, :data:`DITHER_FRACTION` of ``u_max``) and the PI bandwidths
    (n,) in rad/s. Every amplitude scales with the motor: speeds with ``n_max``/``n_nom``,
    references with ``i_max``, dither with ``u_max``; hold times are in samples and the PI
    bandwidths in rad/s. Shared with other data sources (gym-electric-motor) so that the same seed
    gives the same excitation.

    ``rated``: the draws reach the rated region, references up to ``i_max`` and a fifth of the
    uniform speed draws at ``n_max`` (:data:`REFERENCE_REACH`, :data:`RATED_SPEED_SPAN`);
    otherwise references up to 0.95 ``i_max`` and speeds uniform below ``n_max``. Both take
    the same draws from ``rng`` in the same order. ``headroom`` (V) is kept free of the
    references' steady-state voltage: the voltage an inverter loses (:func:`inverter_headroom`),
    without which the PI behind it runs out of voltage at ``n_max`` and loses the current.
    """
    p = motor.motor_params
    omega = np.empty((n, t_len))
    ref = np.empty((n, t_len, 2))
    dither = np.empty((n, t_len, 2))
    wc = np.empty(n)
    for j in range(n):
        omega[j] = _speed_profile(rng, t_len, p, rated)
        starts = _holds(rng, t_len, 30, 300)
        for lo, hi in zip(starts, [*starts[1:], t_len], strict=True):
            if rng.random() < 0.05:
                ref[j, lo:hi] = 0.0
            else:
                # feasible until the next reference has been reached (speed steps)
                window = omega[j, lo:min(hi + 300, t_len)]
                w_top = float(window[np.argmax(np.abs(window))])
                ref[j, lo:hi] = _reference(rng, motor, w_top, reach=REFERENCE_REACH[rated],
                                           headroom=headroom)
        amp = rng.uniform(0.0, dither_amplitude(p))
        starts = _holds(rng, t_len, 1, 10)
        for lo, hi in zip(starts, [*starts[1:], t_len], strict=True):
            dither[j, lo:hi] = rng.uniform(-amp, amp, 2)
        wc[j] = 2 * np.pi * rng.uniform(100.0, 500.0)
    return omega, ref, dither, wc


def inverter_headroom(inverter: Inverter | None, u_dc: float, ts: float) -> float:
    """The dq voltage in V that ``inverter`` loses against the command: the fundamental
    (``4 / pi`` times) of the square-wave phase error of its dead time and device drop; 0
    without one (or one not enabled)."""
    if inverter is None or not inverter.enabled:
        return 0.0
    return 4.0 / np.pi * inverter.phase_voltage(u_dc, ts)


def check_counts(n_trajectories: Any, n_steps: Any) -> tuple[int, int]:
    """``(N, T)`` as ints; :class:`ConfigError` unless both are integers >= 1."""
    for name, v in (("n_trajectories", n_trajectories), ("n_steps", n_steps)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ConfigError(f"{name}: expected an integer >= 1, got {v!r}")
    return int(n_trajectories), int(n_steps)


#: ``step(i, state, v, w) -> (i, state, v_applied)``: one sample of the excited motor(s) from
#: currents ``i`` (N, 2) and integration state ``state`` under commands ``v`` (N, 2) at speeds
#: ``w`` (N,); ``state`` is the flux (N, 2) the PI uses, or ``None`` to use ``motor.flux(i)``.
MotorStep = Callable[[np.ndarray, Any, np.ndarray, np.ndarray], tuple[np.ndarray, Any, np.ndarray]]


def pi_excitation(
    draws: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    motor: PMSMBase,
    ts: float,
    i0: np.ndarray,
    state0: Any,
    step: MotorStep,
) -> tuple[np.ndarray, np.ndarray]:
    """The PI loop of :func:`excite` around any motor: ``x`` (N, T + 1, 2), ``u`` (N, T, 3).

    Parameters
    ----------
    draws
        :func:`excitation_draws` (speeds, references, dither, bandwidths).
    motor
        Its flux map is the PI's (references and, where ``step`` gives no flux, the feedback)
        and its parameters give ``R_s`` and the voltage circle.
    ts
        Sample time in s.
    i0, state0
        Initial currents (N, 2) in A and integration state (see :data:`MotorStep`).
    step
        Advances the motor(s) one sample.
    """
    omega, ref, dither, wc = draws
    p = motor.motor_params
    n, t_len = omega.shape
    wi = wc / 10.0  # integral corner a decade below the bandwidth
    x = np.empty((n, t_len + 1, 2))
    u = np.empty((n, t_len, 3))
    i, state = i0, state0
    z = np.zeros((n, 2))
    psi_ref = motor.flux(ref.reshape(-1, 2)).reshape(n, t_len, 2)
    x[:, 0] = i
    for k in range(t_len):
        w = omega[:, k]
        psi = state if state is not None else motor.flux(i)
        e = psi_ref[:, k] - psi
        ff = np.stack([p.r_s * i[:, 0] - w * psi[:, 1], p.r_s * i[:, 1] + w * psi[:, 0]], axis=1)
        v, a = limit_priority(ff, wc[:, None] * e + z + dither[:, k], p.u_max)
        # conditional integration (anti-windup): integrate only while the PI part is unclipped
        z = z + np.where(a[:, None] >= 1.0, ts * wi[:, None] * wc[:, None] * e, 0.0)
        i, state, v_applied = step(i, state, v, w)
        x[:, k + 1] = i
        u[:, k, :2] = v_applied
        u[:, k, 2] = w
    return x, u


def excite(
    n_trajectories: int,
    n_steps: int,
    seed: int,
    ts: float = 1e-4,
    params: PMSMParams | None = None,
    truth: bool = True,
    substeps: int | None = None,
    inverter: Inverter | None = None,
    rated: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Training data: the PMSM in closed loop with a PI tracking random current references.

    An open-loop voltage step of a few volts would drive hundreds of amperes (R_s = 18 mOhm),
    so the motor is excited in closed loop (docs/design.md section 7):

    - speed (exogenous, held by a load machine), one profile per trajectory: constant, a ramp,
      steps, or nominal speed with a slow 5 % ripple; speeds up to ``n_max`` (a fifth of the
      uniform draws at ``n_max``), 40 % of the draws at 0.85-1.12 ``n_nom``, 20 % negative;
    - references: piecewise constant, held 30-300 samples, uniform in ``|i| <= i_max``
      (``i_d`` folded to ``<= 0`` with probability 0.6, 5 % zero), each one feasible (steady-state
      voltage plus the inverter's loss within 95 % of the circle) at the segment's top speed
      incl. the next 300 samples, so that at high speed they are field-weakening points with
      negative ``i_d``;
    - the PI: discrete, on the flux error ``psi(i_ref) - psi(i)`` with the motor's own flux map,
      i.e. a current PI with gains ``L_diff omega_c`` (bandwidth ``omega_c`` drawn per trajectory
      in 2 pi [100, 500] rad/s, integral corner a decade lower), decoupling feed-forward
      ``R i + omega_e J psi``, conditional-integration anti-windup;
    - the voltage limit: the PI part is shortened (feed-forward kept) until the command fits
      in the inverter's circle, so that saturated transients keep the direction of the
      correction (an angle-preserving clip of the sum loses the flux at high speed);
    - voltage dither: piecewise constant, held 1-10 samples, amplitude drawn per trajectory in
      [0, DITHER_FRACTION u_max] (4.6 % of the circle: 8 V on the shipped 300 V motor), added
      to the PI output.

    The *commanded* voltages (inside the circle) and the speed are recorded as ``u``: what a
    drive knows. With an ``inverter`` its dead time, device drop and PWM rotation act between
    the command and the motor (:func:`~icndm_mpc.plants.pmsm.inverter.terminal_voltage`, the
    electrical angle starting at 0 and turning with each trajectory's speed), so a model
    trained on the data learns them; without one the command is what acts. The currents stay
    within about 1.05 ``i_max`` (the dither's excursions).

    Parameters
    ----------
    n_trajectories, n_steps
        Batch size N and samples per trajectory T.
    seed
        Seed of all random draws (the result is a deterministic function of the arguments).
    ts
        Sample time in s.
    params
        Motor parameters (default :class:`PMSMParams`).
    truth
        Simulate the saturating :class:`PMSMTruth` (default) or the :class:`PMSMNominal`.
    substeps
        RK4 substeps per sample (default: the motor's ``default_substeps``).
    inverter
        The inverter between command and motor (``None``: none, the command acts).
    rated
        Draws that reach the rated region (:func:`excitation_draws`; default): references up
        to ``i_max``, speeds at ``n_max`` in both directions; ``False``: the earlier reach.

    Returns
    -------
    tuple
        ``x`` (N, T + 1, 2) true currents in A and ``u`` (N, T, 3) applied ``(v_d, v_q)`` in V
        and ``omega_e`` in rad/s.
    """
    n, t_len = check_counts(n_trajectories, n_steps)
    ts = positive(ts, "ts")
    motor: PMSMBase = PMSMTruth(params) if truth else PMSMNominal(params)
    substeps = motor.default_substeps if substeps is None else int(substeps)
    if substeps < 1:
        raise ConfigError(f"substeps: expected an integer >= 1, got {substeps}")
    rng = np.random.default_rng(seed)
    draws = excitation_draws(rng, motor, n, t_len, rated,
                             inverter_headroom(inverter, motor.motor_params.u_dc, ts))

    theta = np.zeros(n)
    on = inverter is not None and inverter.enabled

    def step(i: np.ndarray, state: Any, v: np.ndarray, w: np.ndarray) -> tuple[Any, ...]:
        nonlocal theta
        v_act = v
        if on:
            v_act = np.stack(terminal_voltage(v[:, 0], v[:, 1], i[:, 0], i[:, 1], theta, w,
                                              motor.motor_params.u_dc, ts, inverter), axis=1)
            theta = np.remainder(theta + w * ts, 2.0 * np.pi)
        uk = np.concatenate([v_act, w[:, None]], axis=1)
        state, i = motor.advance(state, i, uk, ts, substeps)
        return i, state, v

    i0 = draws[1][:, 0].copy()  # start in steady state at the first reference
    return pi_excitation(draws, motor, ts, i0, motor_state(motor, i0), step)
