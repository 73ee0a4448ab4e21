"""gym-electric-motor's continuous current-control PMSM as an independent plant and data source.

The optional extra ``gem`` (``pip install icndm-mpc[gem]``) provides gym-electric-motor (GEM);
this module imports it only when a plant is built, so the rest of the toolkit works without it.

What GEM simulates (``gem.make("Cont-CC-PMSM-v0", ...)``, read from its source, version 3.0.3):

- motor: ``PermanentMagnetSynchronousMotor``, the constant-inductance dq model
  ``L_d di_d/dt = u_d - R i_d + p w L_q i_q``, ``L_q di_q/dt = u_q - R i_q - p w (L_d i_d +
  psi_p)``, ``d eps/dt = p w`` (``w`` mechanical speed in rad/s, ``p`` pole pairs). Its default
  parameters are our :class:`~icndm_mpc.plants.pmsm.PMSMParams` defaults (``p``, ``l_d``,
  ``l_q``, ``r_s``, ``psi_p``, ``i_max = 400 A``, ``n_max = 4000 rpm``); GEM has no saturation,
  so the ``*_inf``, ``i_sat_*`` and cross-saturation fields are not used;
- inverter: ``ContB6BridgeConverter`` (three averaged half bridges), action ``a_abc`` in
  ``[-1, 1]^3``, phase voltage ``a u_dc / 2`` against the DC-link midpoint, supply
  ``IdealVoltageSupply(u_nominal=u_dc)``;
- discretisation: each ``env.step`` lasts ``tau`` (our ``ts``). At its start GEM turns the abc
  voltage into dq with the start-of-sample rotor angle and holds that dq voltage for the whole
  sample (a zero-order hold in the rotor frame, as our :class:`PMSMPlant` does); the ODE
  (speed, ``i_sd``, ``i_sq``, ``eps``) is integrated with ``scipy.integrate.ode`` (dopri5,
  adaptive, here ``rtol = atol = 1e-9``) and the analytic Jacobian;
- observations: all states divided by their limits (``i`` by ``i_max``, ``u_sd``/``u_sq``/phase
  voltages by ``u_dc / 2``, ``omega`` by the speed limit in rad/s, ``epsilon`` by pi).

The mapping done here (:class:`GEMPlant`):

- dq command (V) -> abc: GEM's own ``ThreePhaseMotor.t_32(q(v_dq, eps_k))`` with the rotor angle
  ``eps_k`` at the start of the sample, then min-max zero-sequence injection (the common-mode
  voltage does not drive currents in the star-connected motor; GEM's Clarke transform removes
  it), so every ``|v_dq| <= u_dc / sqrt(3)`` fits in the phase limits ``+-u_dc / 2`` and GEM
  applies exactly the commanded dq voltage. GEM's ``DqToAbcActionProcessor`` (its dq action
  space) is not used: it advances the angle by half a sample (with the previous sample's speed),
  which in GEM's own rotor-frame hold rotates the applied dq voltage by ``p w ts / 2``, and it
  has no zero-sequence injection (limit ``u_dc / 2``);
- abc action = phase voltage / (``u_dc`` / 2); measurements: observation times the limits;
- speed: a ``ConstantSpeedLoad`` (``d w/dt = 0``); the electrical speed given to :meth:`step`
  is written into the ODE state at the start of each sample (through the public
  ``set_initial_value`` of our own solver instance), so the speed is piecewise constant per
  sample, as in :class:`~icndm_mpc.plants.pmsm.PMSMPlant`;
- initial current: written into the ODE state after ``env.reset`` the same way (GEM's own
  initializer only accepts currents up to the nominal 240 A);
- GEM's current constraint (episode end at ``|i| > i_max``) is switched off: the closed loop
  records limit violations instead of stopping; no reward or visualisation is used;
- computation delay, sensor noise and offset are applied here, in dq, as by ``PMSMPlant``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError, SolverError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.plants.drive import CurrentSensor, DelayLine, SensedPlant, check_delay
from icndm_mpc.plants.pmsm.excitation import check_counts, excitation_draws, pi_excitation
from icndm_mpc.plants.pmsm.models import PMSMBase, PMSMNominal
from icndm_mpc.plants.pmsm.params import PMSMParams, resolve_params
from icndm_mpc.plants.pmsm.plant import CLIP_RTOL, project_to_circle

__all__ = [
    "GEM_ENV_ID",
    "GEMPlant",
    "GEMSystem",
    "gem_available",
    "gem_version",
    "gem_excite",
]

#: The gym-electric-motor environment this module adapts.
GEM_ENV_ID = "Cont-CC-PMSM-v0"

#: dopri5 tolerances (relative, and absolute in rad/s, A, rad) of GEM's ODE solver.
_RTOL = 1e-9
_ATOL = 1e-9


def gem_available() -> bool:
    """True when gym-electric-motor can be imported."""
    try:
        import gym_electric_motor  # noqa: F401
    except ImportError:
        return False
    return True


def gem_version() -> str | None:
    """Installed gym-electric-motor version, or ``None``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gym-electric-motor")
    except PackageNotFoundError:
        return None


def _require_gem() -> Any:
    try:
        import gym_electric_motor
    except ImportError as exc:
        raise ConfigError(
            "gym-electric-motor: expected it installed for the 'gem' plant "
            f"(pip install 'icndm-mpc[gem]'), got ImportError: {exc}"
        ) from exc
    return gym_electric_motor


class GEMPlant(SensedPlant):
    """GEM's ``Cont-CC-PMSM-v0`` as a :class:`icndm_mpc.plants.protocol.Plant` of
    :func:`~icndm_mpc.closedloop.sim.closed_loop` (constant supply: ``u_dc_measured`` is ``u_dc``).

    Parameters
    ----------
    params
        Motor and inverter parameters (default :class:`PMSMParams`, GEM's default motor); GEM
        uses ``p, l_d, l_q, r_s, psi_p, i_max, i_nom, n_max, n_nom, u_dc``.
    ts
        Sample time in s (GEM's ``tau``).
    delay_steps
        0, or 1: the voltage commanded at sample ``k`` acts during ``[t_{k+1}, t_{k+2})``.
    noise_std
        Standard deviation of the Gaussian current-sensor noise in A (per axis).
    offset
        Current-sensor offset ``(d, q)`` in A.
    seed
        Seed of the noise generator (re-seeded by every :meth:`reset`) and of GEM's reset.

    Notes
    -----
    Units: currents A, voltages V, electrical speed rad/s. See the module docstring for GEM's
    discretisation and the dq/abc mapping. Each command is projected onto the circle
    ``|v| <= u_max = u_dc / sqrt(3)`` (angle preserved) before the delay.
    """

    def __init__(
        self,
        params: PMSMParams | None = None,
        ts: float = 1e-4,
        delay_steps: int = 0,
        noise_std: float = 0.0,
        offset: tuple[float, float] = (0.0, 0.0),
        seed: int = 0,
    ) -> None:
        self.params = resolve_params(params, {})
        self.ts = positive(ts, "ts")
        self._line = DelayLine(check_delay(delay_steps, most=1))
        self.delay_steps = self._line.steps
        self.sensor = CurrentSensor(noise_std, offset, seed)
        self.env, self._solver = self._make_env()
        self._build_indices()
        self.reset()

    # -- construction ---------------------------------------------------------------------

    def _make_env(self) -> tuple[Any, Any]:
        gem = _require_gem()
        from gym_electric_motor.physical_systems.electric_motors import (
            PermanentMagnetSynchronousMotor,
        )
        from gym_electric_motor.physical_systems.mechanical_loads import ConstantSpeedLoad
        from gym_electric_motor.physical_systems.solvers import ScipyOdeSolver

        p = self.params
        rpm = math.pi / 30.0  # mechanical rpm -> rad/s
        motor = PermanentMagnetSynchronousMotor(
            motor_parameter={"p": int(p.p), "l_d": p.l_d, "l_q": p.l_q, "r_s": p.r_s,
                             "psi_p": p.psi_p},
            limit_values={"i": p.i_max, "omega": p.n_max * rpm, "u": p.u_dc},
            nominal_values={"i": p.i_nom, "omega": p.n_nom * rpm, "u": p.u_dc},
        )
        solver = ScipyOdeSolver(integrator="dopri5", rtol=_RTOL, atol=_ATOL)
        env = gem.make(
            GEM_ENV_ID,
            motor=motor,
            load=ConstantSpeedLoad(omega_fixed=0.0),
            supply={"u_nominal": p.u_dc},
            ode_solver=solver,
            tau=self.ts,
            constraints=(),
            visualization=(),
            # gymnasium's passive checker warns once when an observation leaves [-1, 1]
            # (the torque at currents above the nominal 240 A): not an error for a plant
            disable_env_checker=True,
        )
        return env, solver

    def _build_indices(self) -> None:
        base = self.env.unwrapped
        names = list(base.state_names)
        need = ("omega", "i_sd", "i_sq", "u_sd", "u_sq", "epsilon", "u_sup")
        missing = [n for n in need if n not in names]
        if missing:
            raise ConfigError(f"{GEM_ENV_ID}: expected states {list(need)}, missing {missing} "
                              f"(got {names})")
        self._idx = {n: names.index(n) for n in need}
        self._limits = np.asarray(base.limits, dtype=float)
        ps = base.physical_system
        motor = ps.electrical_motor
        n_mech = len(ps.mechanical_load.state_names)
        # ODE state = mechanical states (omega first) then the motor's (i_sd, i_sq, epsilon)
        self._ode = {"omega": ps.mechanical_load.OMEGA_IDX, "i_sd": n_mech + motor.I_SD_IDX,
                     "i_sq": n_mech + motor.I_SQ_IDX, "epsilon": n_mech + motor.EPSILON_IDX}
        self._pole_pairs = int(motor.motor_parameter["p"])
        self._u_dc = float(ps.supply.u_nominal)
        from gym_electric_motor.physical_systems.electric_motors import ThreePhaseMotor

        self._t32, self._q = ThreePhaseMotor.t_32, ThreePhaseMotor.q

    # -- interface ----------------------------------------------------------------------------

    @property
    def u_max(self) -> float:
        """Voltage limit in V (``u_dc / sqrt(3)``, reached with zero-sequence injection)."""
        return self.params.u_max

    @property
    def i_max(self) -> float:
        """Current limit in A."""
        return self.params.i_max

    @property
    def i_true(self) -> np.ndarray:
        """True (noise-free) currents (2,) in A."""
        return self._i.copy()

    @property
    def last_applied_voltage(self) -> np.ndarray:
        """dq voltage (2,) in V that GEM held during the last sample (after circle and delay)."""
        return self._v_applied.copy()

    @property
    def u_dc_measured(self) -> float:
        """DC-link voltage in V at the current sample instant (GEM's constant supply)."""
        return self._u_dc

    @property
    def clipped(self) -> bool:
        """Whether the voltage circle cut the voltage that acted during the last sample."""
        return self._clipped

    @property
    def observation(self) -> np.ndarray:
        """GEM's last (normalised) state observation, all 14 states."""
        return self._obs.copy()

    def reset(self, i0: Any = (0.0, 0.0), v0: Any = (0.0, 0.0),
              seed: int | None = None) -> np.ndarray:
        """Reset GEM, set the true current to ``i0`` (A) at rotor angle 0 and return its
        measurement (2,) in A.

        ``v0`` is the voltage pending in the delay line (acts during the first sample when
        ``delay_steps = 1``); ``seed`` replaces the constructor's seed for this run.
        """
        i0 = as_array(i0, "i0", (2,))
        seed = self.seed if seed is None else int(seed)
        obs, _ = self.env.reset(seed=seed)
        self._obs = np.asarray(obs[0], dtype=float)
        y = np.array(self._solver.y, dtype=float)
        y[self._ode["i_sd"]], y[self._ode["i_sq"]] = i0
        y[self._ode["epsilon"]] = 0.0
        self._solver.set_initial_value(y, self._solver.t)
        self._i = i0.copy()
        v0 = as_array(v0, "v0", (2,))
        self._line.fill((project_to_circle(v0, self.u_max),
                         bool(np.hypot(*v0) > self.u_max * (1.0 + CLIP_RTOL))))
        self._v_applied = np.zeros(2)
        self._clipped = False
        self.sensor.reseed(seed)
        self.k = 0
        return self._measure()

    def _measure(self) -> np.ndarray:
        return self.sensor.measure(self._i)

    def abc_action(self, v_dq: np.ndarray, eps: float) -> np.ndarray:
        """GEM's normalised abc action (3,) for the dq voltage ``v_dq`` (V) at rotor angle
        ``eps`` (rad): dq -> abc with GEM's transforms, min-max zero-sequence injection, divided
        by ``u_dc / 2``."""
        abc = np.asarray(self._t32(self._q(v_dq, eps)), dtype=float)
        abc = abc - 0.5 * (abc.max() + abc.min())
        return abc / (0.5 * self._u_dc)

    def step(self, v_cmd: Any, omega_e: float) -> np.ndarray:
        """Apply ``v_cmd`` (2,) in V for one sample at electrical speed ``omega_e`` (rad/s) and
        return the measured current (2,) in A at the next sample instant.

        Raises
        ------
        ShapeError, NonFiniteError
            For a command that is not two finite numbers or a speed that is not one.
        ConfigError
            For a speed beyond GEM's speed limit (``n_max``).
        SolverError
            If GEM's ODE solver stops short of the sample's end or returns non-finite currents.
        """
        v_in = as_array(v_cmd, "v_cmd", (2,))
        clipped = bool(np.hypot(*v_in) > self.u_max * (1.0 + CLIP_RTOL))
        v = project_to_circle(v_in, self.u_max)
        w = float(as_array(omega_e, "omega_e", ()))
        if abs(w) > self.params.omega_e_max * (1 + 1e-9):
            raise ConfigError(f"omega_e: expected |omega_e| <= {self.params.omega_e_max:.6g} "
                              f"rad/s (GEM's speed limit), got {w:.6g}")
        v, clipped = self._line.push((v, clipped))
        y = np.array(self._solver.y, dtype=float)
        t_start = float(self._solver.t)
        w_mech = w / self._pole_pairs
        if y[self._ode["omega"]] != w_mech:  # speed held by the load machine, set per sample
            y[self._ode["omega"]] = w_mech
            self._solver.set_initial_value(y, t_start)
        action = self.abc_action(v, float(y[self._ode["epsilon"]]))
        (obs, _ref), _reward, _terminated, _truncated, _info = self.env.step(action)
        t_end = float(self._solver.t)
        if not math.isclose(t_end, t_start + self.ts, rel_tol=1e-9, abs_tol=1e-12 * self.ts):
            raise SolverError(f"GEMPlant.step: GEM's ODE solver stopped at t = {t_end:.9g} s "
                              f"instead of {t_start + self.ts:.9g} s at sample {self.k}")
        state = np.asarray(obs, dtype=float) * self._limits
        i = state[[self._idx["i_sd"], self._idx["i_sq"]]]
        if not np.all(np.isfinite(i)):
            raise SolverError(f"GEMPlant.step: expected finite currents, got {i.tolist()} at "
                              f"sample {self.k}")
        self._obs = np.asarray(obs, dtype=float)
        self._i = i
        self._v_applied = state[[self._idx["u_sd"], self._idx["u_sq"]]]
        self._clipped = clipped
        self.k += 1
        return self._measure()


class GEMSystem(PMSMBase):
    """The GEM PMSM as a registered plant (``get_system("gem")``, ``icndm-mpc simulate gem``).

    States ``(i_d, i_q)`` in A, inputs ``(v_d, v_q, omega_e)`` in (V, V, rad/s), as the PMSM.
    :meth:`f` is GEM's own motor ODE (``electrical_ode``); :meth:`simulate` steps GEM itself
    (open loop, zero-order-hold dq voltages, see :class:`GEMPlant`).

    Parameters
    ----------
    params
        Motor parameters (default :class:`PMSMParams`); keyword overrides of its fields are
        accepted too.
    """

    # Names, units, parameters and limits as the PMSM plants (PMSMBase).
    name = "gem"
    #: GEM integrates adaptively (dopri5); there are no fixed substeps.
    default_substeps = 1

    def excite(self, n_trajectories: int, n_steps: int, seed: int,
               ts: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The closed-loop PI excitation on GEM, :func:`gem_excite` (see :meth:`System.excite`)."""
        x, u = gem_excite(n_trajectories, n_steps, seed, ts=ts, params=self.motor_params)
        return x, u, {
            "kind": f"closed-loop PI excitation on gym-electric-motor {GEM_ENV_ID} "
                    "(icndm_mpc.plants.gem.gem_excite)",
            "gym_electric_motor": gem_version(),
        }

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Current derivative (B, 2) in A/s from GEM's ``electrical_ode``."""
        _require_gem()
        from gym_electric_motor.physical_systems.electric_motors import (
            PermanentMagnetSynchronousMotor,
        )

        x = as_array(x, "x", (None, 2))
        u = as_array(u, "u", (x.shape[0], 3))
        p = self.motor_params
        motor = PermanentMagnetSynchronousMotor(
            motor_parameter={"p": int(p.p), "l_d": p.l_d, "l_q": p.l_q, "r_s": p.r_s,
                             "psi_p": p.psi_p})
        out = np.empty_like(x)
        for b in range(x.shape[0]):
            d = motor.electrical_ode(np.r_[x[b], 0.0], u[b, :2], u[b, 2] / p.p)
            out[b] = d[:2]
        return out

    def simulate(
        self,
        x0: np.ndarray,
        u: np.ndarray,
        ts: float | None = None,
        substeps: int | None = None,
        t0: float = 0.0,
    ) -> np.ndarray:
        """Simulate GEM open loop from currents ``x0`` (B, 2) or (2,) under inputs ``u``
        (B, T, 3) or (T, 3); returns currents (B, T + 1, 2) or (T + 1, 2). ``substeps`` and
        ``t0`` are ignored (adaptive solver, time-invariant plant)."""
        ts = positive(self.default_ts if ts is None else ts, "ts")
        single = np.ndim(x0) == 1
        x0 = as_array(np.atleast_2d(x0), "x0", (None, 2))
        u = as_array(u[None] if single and np.ndim(u) == 2 else u, "u", (None, None, 3))
        if u.shape[0] != x0.shape[0]:
            raise ShapeError(f"u: expected batch {x0.shape[0]} (as x0), got {u.shape[0]}")
        plant = GEMPlant(self.motor_params, ts=ts)
        out = np.empty((x0.shape[0], u.shape[1] + 1, 2))
        for b in range(x0.shape[0]):
            out[b, 0] = plant.reset(x0[b])
            for k in range(u.shape[1]):
                out[b, k + 1] = plant.step(u[b, k, :2], u[b, k, 2])
        return out[0] if single else out


def gem_excite(
    n_trajectories: int,
    n_steps: int,
    seed: int,
    ts: float = 1e-4,
    params: PMSMParams | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Training data from GEM: the GEM PMSM in closed loop with a PI tracking random references.

    The recipe of :func:`icndm_mpc.plants.pmsm.excite` (same random draws for the same
    arguments: speed profiles up to ``n_max``, piecewise-constant feasible references in
    ``|i| <= 0.95 i_max``, a discrete PI with bandwidth drawn in 2 pi [100, 500] rad/s,
    decoupling feed-forward, feed-forward-priority voltage limit, conditional integration,
    voltage dither up to 4.6 % of ``u_max``), with the constant-inductance flux map (GEM's
    motor model) in the PI and the reference feasibility check, and GEM stepping the motor
    (no delay, no noise).

    Parameters
    ----------
    n_trajectories, n_steps
        Batch size N and samples per trajectory T.
    seed
        Seed of all random draws.
    ts
        Sample time in s.
    params
        Motor parameters (default :class:`PMSMParams`).

    Returns
    -------
    tuple
        ``x`` (N, T + 1, 2) currents in A (GEM's, measured noise-free) and ``u`` (N, T, 3) the
        dq voltages GEM applied (V) and the electrical speed (rad/s).
    """
    n, t_len = check_counts(n_trajectories, n_steps)
    ts = positive(ts, "ts")
    motor = PMSMNominal(params)
    rng = np.random.default_rng(seed)
    # the same draws, in the same order, as pmsm.excite
    draws = excitation_draws(rng, motor, n, t_len)
    plants = [GEMPlant(motor.motor_params, ts=ts, seed=int(seed) + j) for j in range(n)]

    def step(i: np.ndarray, state: None, v: np.ndarray, w: np.ndarray) -> tuple[Any, ...]:
        i_next = np.stack([pl.step(v[j], w[j]) for j, pl in enumerate(plants)])
        return i_next, None, np.stack([pl.last_applied_voltage for pl in plants])

    try:
        i0 = np.stack([pl.reset(draws[1][j, 0]) for j, pl in enumerate(plants)])
        return pi_excitation(draws, motor, ts, i0, None, step)
    finally:
        for pl in plants:
            pl.env.close()
