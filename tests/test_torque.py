"""Torque from a prediction model (control/torque.py), references from it
(control/references.py), the ``references`` command and the profiles built with them."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, DataFileError, ShapeError, SolverError
from icndm_mpc.campaigns.profile import load_profile
from icndm_mpc.campaigns.scenario import PROFILE, reference_profile
from icndm_mpc.cli import main
from icndm_mpc.control.references import MODES, ReferenceGenerator, ReferenceLUT, reference_lut
from icndm_mpc.control.settings import ReferenceSettings
from icndm_mpc.control.torque import (
    ModelFluxMap,
    analytic_flux_map,
    model_flux_map,
    rated_torque,
    steady_state_inputs,
    torque_accuracy,
)
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.motor import load_motor
from icndm_mpc.plants.pmsm import (
    PMSMParams,
    PMSMTruth,
    electromagnetic_torque,
    flux_linkage,
    nominal_flux_linkage,
    steady_state_voltage,
)

P = PMSMParams()


@pytest.fixture(scope="module")
def truth_map() -> ModelFluxMap:
    return model_flux_map(to_casadi(PMSMTruth(P)), P, points=31, speeds=4)


@pytest.fixture(scope="module")
def nominal_gen() -> ReferenceGenerator:
    return ReferenceGenerator(analytic_flux_map(P, nominal_flux_linkage, points=31), P)


def test_steady_state_inputs_hold_the_currents():
    model = to_casadi(PMSMTruth(P))
    rng = np.random.default_rng(0)
    i = rng.uniform(-300, 300, (20, 2))
    w = rng.uniform(0, P.omega_e_max, 20)
    v = steady_state_inputs(model, i, w)
    np.testing.assert_allclose(v.T, steady_state_voltage(i[:, 0], i[:, 1], w, P), atol=1e-8)
    with pytest.raises(ShapeError, match="PMSM model"):
        steady_state_inputs(SimpleNamespace(n_states=2, n_inputs=1, n_exogenous=0), i, w)
    with pytest.raises(ShapeError, match="currents"):
        steady_state_inputs(model, i[:, :1], w)


def test_flux_map_of_a_model_is_its_flux(truth_map):
    # the truth through its exported model: flux and the R i part recovered; at the grid points
    # and between them (cubic splines over 31 x 31 points)
    g = truth_map.i_d
    gd, gq = np.meshgrid(g, g, indexing="ij")
    psi = flux_linkage(gd, gq, P)
    np.testing.assert_allclose(truth_map.psi_d, psi[0], atol=1e-9)
    np.testing.assert_allclose(truth_map.psi_q, psi[1], atol=1e-9)
    np.testing.assert_allclose(truth_map.v0_d, P.r_s * gd, atol=1e-9)
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-P.i_max, P.i_max, (2, 200))
    err = truth_map.torque(a, b) - electromagnetic_torque(a, b, P)
    assert np.abs(err).max() < 1e-3 * rated_torque(P)
    assert truth_map.covered.all()  # every point reachable at the lowest speed (1000 rpm)
    # a 30 V DC link: at large currents even the lowest speed needs more voltage than there is;
    # those points take the lowest speed's slope (exact here, the model being the truth)
    weak = PMSMParams(u_dc=30.0)
    small = model_flux_map(to_casadi(PMSMTruth(weak)), weak, points=9, speeds=4)
    assert small.covered.any() and not small.covered.all()
    sd, sq = np.meshgrid(small.i_d, small.i_q, indexing="ij")
    np.testing.assert_allclose(small.psi_d, flux_linkage(sd, sq, weak)[0], atol=1e-9)


def test_torque_accuracy_of_the_datasheet_grows_with_current(truth_map):
    nominal = analytic_flux_map(P, nominal_flux_linkage, points=31)
    exact = torque_accuracy(truth_map, P, points=21)
    datasheet = torque_accuracy(nominal, P, points=21)
    assert [r["band_i_max"] for r in exact] == [0.25, 0.5, 0.75, 1.0]
    assert max(r["max_abs_error_pct_rated"] for r in exact) < 0.1
    errs = [r["max_abs_error_pct_rated"] for r in datasheet]
    assert errs == sorted(errs) and errs[-1] > 10 * errs[0] > 0
    # against its own flux the datasheet map is exact
    own = torque_accuracy(nominal, P, flux=nominal_flux_linkage, points=21)
    assert max(r["max_abs_error_Nm"] for r in own) < 1e-6


def test_mtpa_of_constant_inductances_is_the_closed_form(nominal_gen):
    # MTPA of psi = (L_d i_d + psi_p, L_q i_q): i_d = (psi_p - sqrt(psi_p^2 + 8 dL^2 I^2)) /
    # (4 dL), dL = L_q - L_d, for the current magnitude I the generator chose
    dl = P.l_q - P.l_d
    step = math.pi / (nominal_gen.settings.angles - 1)
    for frac in (0.1, 0.5, 1.0):
        t = frac * rated_torque(P, nominal_flux_linkage)
        r = nominal_gen.reference(t, 0.0)
        assert r.mode == "mtpa" and r.reached
        assert r.torque == pytest.approx(t, rel=1e-9)
        assert electromagnetic_torque(r.i_d, r.i_q, P, nominal_flux_linkage) == \
            pytest.approx(t, rel=1e-6)
        mag = math.hypot(r.i_d, r.i_q)
        i_d = (P.psi_p - math.sqrt(P.psi_p**2 + 8 * dl**2 * mag**2)) / (4 * dl)
        assert r.i_d == pytest.approx(i_d, abs=2 * step * mag)
    neg = nominal_gen.reference(-0.5 * rated_torque(P, nominal_flux_linkage), 0.0)
    pos = nominal_gen.reference(0.5 * rated_torque(P, nominal_flux_linkage), 0.0)
    assert (neg.i_d, -neg.i_q) == pytest.approx((pos.i_d, pos.i_q), abs=1e-9)


def test_field_weakening_uses_the_voltage_margin(nominal_gen):
    w = P.omega_e_max
    t = 0.75 * rated_torque(P, nominal_flux_linkage)
    mtpa = nominal_gen.reference(t, 0.0)
    assert math.hypot(*steady_state_voltage(mtpa.i_d, mtpa.i_q, w, P, nominal_flux_linkage)) \
        > 0.9 * P.u_max  # the MTPA point needs more than the margin at this speed
    r = nominal_gen.reference(t, w)
    assert r.mode == "field weakening" and r.reached and r.i_d < mtpa.i_d
    v = math.hypot(*steady_state_voltage(r.i_d, r.i_q, w, P, nominal_flux_linkage))
    assert 0.9 * P.u_max * 0.99 <= v <= 0.9 * P.u_max
    assert r.torque == pytest.approx(t, rel=1e-9)
    # zero torque above the speed where the magnet alone exceeds the margin: field current
    fast = 1.2 * P.u_max / P.psi_p
    z = nominal_gen.reference(0.0, fast)
    assert z.reached and z.i_d < 0 and abs(z.torque) < 1e-6 * rated_torque(P)


def test_beyond_the_envelope_gives_the_largest_torque_within_the_limits(nominal_gen):
    w = P.omega_e_max
    r = nominal_gen.reference(3.0 * rated_torque(P, nominal_flux_linkage), w)
    assert not r.reached and r.mode in ("mtpv", "current limit")
    assert math.hypot(r.i_d, r.i_q) <= P.i_max and r.voltage <= 0.9 * P.u_max
    rng = np.random.default_rng(2)
    mag, ang = P.i_max * np.sqrt(rng.uniform(0, 1, 50000)), rng.uniform(0, np.pi, 50000)
    a, b = mag * np.cos(ang), mag * np.sin(ang)
    ok = np.hypot(*steady_state_voltage(a, b, w, P, nominal_flux_linkage)) <= 0.9 * P.u_max
    best = electromagnetic_torque(a[ok], b[ok], P, nominal_flux_linkage).max()
    assert r.torque >= 0.99 * best  # within the polar grid's resolution of the true maximum
    assert nominal_gen.max_torque(w)[0] == pytest.approx(r.torque)


def test_lut_lookup_save_and_load(nominal_gen, tmp_path):
    lut = reference_lut(nominal_gen, [-100.0, 0.0, 50.0, 150.0], [0.0, 2000.0, 4000.0])
    assert lut.i_d.shape == (4, 3) and set(np.unique(lut.mode)) <= set(range(len(MODES)))
    got = lut.lookup(50.0, 2000.0)
    assert (float(got.i_d), float(got.i_q)) == (lut.i_d[2, 1], lut.i_q[2, 1])
    assert float(got.torque_Nm) == lut.torque_model_Nm[2, 1] and not got.outside
    path = tmp_path / "lut.npz"
    lut.save(path)
    back = ReferenceLUT.load(path)
    for name in ReferenceLUT._ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(lut, name))
    assert back.meta["voltage_margin"] == 0.9
    np.testing.assert_array_equal(back.fmap.psi_d, nominal_gen.fmap.psi_d)
    assert float(back.lookup(20.0, 1000.0).i_q) == float(lut.lookup(20.0, 1000.0).i_q)
    with pytest.raises(ShapeError, match="increasing"):
        reference_lut(nominal_gen, [1.0, 0.0], [0.0, 1.0])
    np.savez(tmp_path / "bad.npz", torque_Nm=np.zeros(2))
    with pytest.raises(DataFileError, match="missing"):
        ReferenceLUT.load(tmp_path / "bad.npz")


def test_the_lookup_meets_the_command_where_bilinear_reading_misses_it(nominal_gen, tmp_path):
    # MTPA bends most near zero torque: a coarse axis read bilinearly misses the command by
    # about 1 % of rated between its points; the correction along the table's torque direction
    # meets it on the model's torque, with no more current than the corners' and only where
    # the cell's four corners are reached
    lut = reference_lut(nominal_gen, np.linspace(-150.0, 150.0, 7), [0.0, 2000.0, 4000.0])
    t = np.array([12.5, 37.5, 75.0, 125.0, -60.0])
    n = np.array([500.0, 1000.0, 1500.0, 1000.0, 3000.0])
    plain, read = lut.lookup(t, n, correct=False), lut.lookup(t, n)
    miss = np.abs(nominal_gen.fmap.torque(plain.i_d, plain.i_q) - t)
    got = np.abs(nominal_gen.fmap.torque(read.i_d, read.i_q) - t)
    assert miss.max() > 1.0
    assert read.corrected.any() and np.all(got[read.corrected] < 1e-6)
    np.testing.assert_array_equal(read.torque_Nm, nominal_gen.fmap.torque(read.i_d, read.i_q))
    ok = np.isin(lut.mode, [MODES.index("mtpa"), MODES.index("field weakening")])
    a = np.searchsorted(lut.torque_Nm, t) - 1
    b = np.searchsorted(lut.speed_rpm, n) - 1
    four = ok[a, b] & ok[a + 1, b] & ok[a, b + 1] & ok[a + 1, b + 1]
    assert read.corrected.tolist() == four.tolist()
    # within its cell (or the neighbour the correction moved to): no more current than the
    # largest of the two cells' corners along the torque axis
    mag = np.hypot(lut.i_d, lut.i_q)
    for k in np.flatnonzero(read.corrected):
        lo, hi = max(a[k] - 1, 0), min(a[k] + 3, len(lut.torque_Nm))
        assert np.hypot(read.i_d[k], read.i_q[k]) <= mag[lo:hi, b[k]:b[k] + 2].max() + 1e-9
    # a non-finite command has no reference
    nan = lut.lookup([np.nan, 30.0], [1000.0, np.nan])
    assert np.isnan(nan.i_d).all() and np.isnan(nan.i_q).all() and nan.outside.all()
    # a table saved without its flux map (before the correction) still reads, bilinearly
    path = tmp_path / "old.npz"
    lut.save(path)
    with np.load(path) as z:
        np.savez(path, **{k: z[k] for k in z.files if not k.startswith("fmap_")})
    old = ReferenceLUT.load(path)
    assert old.fmap is None
    again = old.lookup(t, n)
    assert not again.corrected.any()
    np.testing.assert_array_equal(again.i_q, plain.i_q)


def test_flux_map_save_and_load(truth_map, tmp_path):
    truth_map.save(tmp_path / "map.npz")
    back = ModelFluxMap.load(tmp_path / "map.npz")
    np.testing.assert_array_equal(back.psi_q, truth_map.psi_q)
    assert back.torque(100.0, 100.0) == truth_map.torque(100.0, 100.0)
    with pytest.raises(ShapeError, match="psi_d"):
        ModelFluxMap(truth_map.i_d, truth_map.i_q, truth_map.psi_d[:-1], truth_map.psi_q,
                     truth_map.v0_d, truth_map.v0_q, truth_map.covered, 3)


def test_reference_settings_are_checked():
    with pytest.raises(ConfigError, match="voltage_margin"):
        ReferenceSettings(voltage_margin=1.2)
    with pytest.raises(ConfigError, match="angles"):
        ReferenceSettings(angles=3)


@pytest.mark.slow
def test_references_command(tmp_path):
    out = tmp_path / "lut.npz"
    assert main(["references", "nominal", "--out", str(out), "--torques", "5",
                 "--speeds", "3"]) == 0
    lut = ReferenceLUT.load(out)
    assert lut.i_d.shape == (5, 3) and (tmp_path / "lut.png").stat().st_size > 0
    # in nameplate terms: the motor file's t_nom, the torque axis +-150 % of it by default
    t_nom = load_motor().t_nom
    assert lut.meta["rated_torque_Nm"] == t_nom and "t_nom" in lut.meta["rated_torque_source"]
    assert lut.torque_Nm[-1] == pytest.approx(1.5 * t_nom) and lut.speed_rpm[-1] == P.n_max
    interp = lut.meta["interpolation"]
    assert interp["cells"] > 0 and interp["corrected"] == interp["cells"]
    assert interp["max_error_pct_rated"] <= 0.2 < interp["bilinear_max_error_pct_rated"]
    for top, want in (("200%", 2.0 * t_nom), ("50", 50.0)):
        assert main(["references", "nominal", "--out", str(out), "--torques", "3", "--speeds",
                     "2", "--max-torque", top, "--max-speed", "1000"]) == 0
        lut = ReferenceLUT.load(out)
        assert lut.torque_Nm[-1] == pytest.approx(want) and lut.speed_rpm[-1] == 1000.0


def test_references_command_bad_input(tmp_path, capsys):
    out = tmp_path / "lut.npz"
    assert main(["references", "no/such/model", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no such path no/such/model" in err and len(err.strip().splitlines()) == 1
    assert main(["references", "truth", "--out", str(out), "--torques", "1"]) == 2
    capsys.readouterr()
    for flag, value, words in (("--max-torque", "lots", "P% of the rated torque"),
                               ("--max-speed", "9000", "n_max = 4000")):
        assert main(["references", "nominal", "--out", str(out), "--torques", "3",
                     "--speeds", "2", flag, value]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, err


#: A 400 V, p = 3, 8400 rpm-nominal motor for the profile test. Chosen: the shipped motor
#: rewound for 2.8x the nominal speed at 1.33x the voltage circle, i.e. psi_p, L_d and L_q
#: scaled by (231 / 173) / (8400 / 3000) = 0.476 (the back-EMF at n_nom is the same 36 % of
#: the circle), with 1.5x the current (600 A limit, 360 A nominal: a larger frame's rating),
#: r_s 12 mOhm, n_max = 4/3 n_nom and the shipped saturation ratios applied to these values.
#: On this motor the earlier profile (speeds x n_nom / 3000, currents x i_max / 400) asked for
#: 309, 257 and 235 V against the 231 V limit in three segments.
MOTOR_400V = """[motor]
p = 3
l_d = 0.176e-3
l_q = 0.571e-3
r_s = 12e-3
psi_p = 31.4e-3
i_max = 600.0
u_dc = 400.0
n_max = 11200.0
i_nom = 360.0
n_nom = 8400.0

[saturation]
l_d_inf = 0.1427e-3
i_sat_d = 450.0
l_q_inf = 0.1713e-3
i_sat_q = 285.0
l_cross = 0.0238e-3
i_cross = 300.0

[drive]
ts = 1e-4
delay_steps = 1
"""


@pytest.mark.parametrize("motor_file", ["motors/default.toml", "400v"])
def test_profile_is_reachable_but_for_its_unreachable_segment(motor_file, tmp_path):
    if motor_file == "400v":
        motor_file = tmp_path / "m400.toml"
        motor_file.write_text(MOTOR_400V)
    p = load_motor(motor_file).params
    refs, w, segs = reference_profile(0.05, 1e-4, p)
    assert [s["name"] for s in segs] == [seg.name for seg in load_profile(PROFILE, p)]
    assert [s["reachable"] for s in segs] == [
        not s["name"].startswith("unreachable") for s in segs]
    assert np.hypot(refs[:, 0], refs[:, 1]).max() <= p.i_max
    assert w.max() == pytest.approx(p.rpm_to_omega_e(p.n_nom))
    # each reference meets its torque command on the datasheet model that made it
    # (or, beyond the motor's envelope at that speed, its largest torque within the margins)
    for s in segs:
        if s["name"].startswith("unreachable"):
            continue
        for (i_d, i_q), t, mode in zip(s["references_A"], s["torque_Nm"], s["reference_modes"],
                                       strict=True):
            tau = electromagnetic_torque(i_d, i_q, p, nominal_flux_linkage)
            if mode in ("mtpa", "field weakening"):
                assert tau == pytest.approx(t, rel=1e-6)
            else:
                assert mode in ("mtpv", "current limit") and abs(tau) < abs(t)


def test_lut_lookup_flags_or_refuses_points_outside_its_table(nominal_gen):
    # a torque beyond the axis and a speed beyond n_max are read at the edge and flagged, the
    # reached torque is the edge's, not the command's; outside="raise" refuses them
    lut = reference_lut(nominal_gen, [-100.0, 0.0, 100.0], [0.0, 2000.0])
    got = lut.lookup([50.0, 200.0, 50.0], [1000.0, 1000.0, 3000.0])
    assert got.outside.tolist() == [False, True, True]
    assert got.torque_read_Nm.tolist() == [50.0, 100.0, 50.0]
    assert got.speed_read_rpm.tolist() == [1000.0, 1000.0, 2000.0]
    edge = lut.lookup(100.0, 1000.0)
    assert float(got.torque_Nm[1]) == float(edge.torque_Nm) and float(got.i_q[1]) == float(edge.i_q)
    with pytest.raises(ConfigError, match=r"200 N m at 1000 rpm \(2 of 3 points outside\)"):
        lut.lookup([50.0, 200.0, 50.0], [1000.0, 1000.0, 3000.0], outside="raise")
    with pytest.raises(ConfigError, match="outside"):
        lut.lookup(0.0, 0.0, outside="clip")


def test_currents_a_model_cannot_hold_are_filled_not_fitted():
    # a model whose voltage saturates at 100 V per axis (tanh), with 0.3 Ohm: at standstill it
    # holds no current above 100 V / 0.3 Ohm = 333 A on an axis. Those points get the nearest
    # solved point's values (finite splines) and are not `covered`.
    import casadi as ca

    from icndm_mpc.export import PredictionModel

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 3)
    vs, r = 100.0 * ca.tanh(u[:2] / 100.0), 0.3
    f = ca.vertcat((vs[0] - r * x[0] + u[2] * P.l_q * x[1]) / P.l_d,
                   (vs[1] - r * x[1] - u[2] * (P.l_d * x[0] + P.psi_p)) / P.l_q)
    model = PredictionModel(ca.Function("f", [x, u], [f]), n_exogenous=1)
    v, ok = steady_state_inputs(model, [[100.0, 0.0], [350.0, 0.0]], 0.0, strict=False)
    assert ok.tolist() == [True, False]
    assert v[0, 0] == pytest.approx(100.0 * math.atanh(100.0 * r / 100.0), rel=1e-9)
    with pytest.raises(SolverError, match="1 of 1 points unconverged"):
        steady_state_inputs(model, [[350.0, 0.0]], 0.0)
    fmap = model_flux_map(model, P, points=11, speeds=3)
    assert np.all(np.isfinite(fmap.psi_d)) and np.all(np.isfinite(fmap.v0_q))
    assert not fmap.covered[0, 0] and fmap.covered[5, 5]
    assert np.isin(fmap.psi_d[0, 0], fmap.psi_d[fmap.covered])  # copied from a solved point
