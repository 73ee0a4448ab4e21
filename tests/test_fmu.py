"""The compiled RTI and the PMSM models as FMI 2.0 co-simulation FMUs: fmpy validates both,
the controller FMU against the datasheet-model plant FMU in fmpy is the library's closed loop
against the harness's plant, ``simulate_fmu`` on recorded inputs gives the library's
voltages, a NaN or out-of-range input is a status and fmi2Warning, two instances are
independent, a reset is a fresh start, the sources rebuild, the write is atomic."""

from __future__ import annotations

import shutil
import subprocess
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from conftest import doc_commands
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    calloc,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    free,
)
from fmpy.validation import validate_fmu

from icndm_mpc._core.errors import ExportError
from icndm_mpc.cli import main
from icndm_mpc.control.compiled import CompiledRTIController, fmu_package
from icndm_mpc.control.compiled.fmu import write_controller_fmu, write_plant_fmu
from icndm_mpc.control.compiled.standalone import (
    REFERENCE_STEPS,
    plant_function,
    write_library,
)
from icndm_mpc.control.plausibility import for_drive
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams

pytestmark = [pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]

PARAMS = PMSMParams()
TS = 1e-4
W_NOM = float(PARAMS.omega_e_nom)
OK, WARNING = 0, 1


class Slave:
    """One instance of an FMU through fmpy's FMI 2.0 binding, its log kept."""

    def __init__(self, path, unzipped, name="a", **params):
        md = read_model_description(str(path))
        self.vars = {v.name: (v.type, v.valueReference) for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(unzipped),
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.log: list[tuple[int, str]] = []
        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._cb = cb  # kept alive as long as the instance
        self.fmu.instantiate(callbacks=cb)
        self.start(**params)

    def _logger(self, env, name, status, category, message):
        self.log.append((status, message.decode()))

    def start(self, **params):
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        self.set(**params)
        self.fmu.exitInitializationMode()

    def set(self, **values):
        for name, v in values.items():
            typ, vr = self.vars[name]
            {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
             "Boolean": self.fmu.setBoolean}[typ]([vr], [v])

    def get(self, *names):
        out = []
        for name in names:
            typ, vr = self.vars[name]
            out.append({"Real": self.fmu.getReal, "Integer": self.fmu.getInteger,
                        "Boolean": self.fmu.getBoolean}[typ]([vr])[0])
        return out

    def step(self, t, h=TS):
        """fmi2DoStep's status (fmpy raises above fmi2Warning)."""
        return self.fmu.fmi2DoStep(self.fmu.component, t, h, 1)

    def close(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One controller FMU (the RTI on the datasheet model, N = 5) and one datasheet-model
    plant FMU (the harness's plant), their settings and model."""
    d = tmp_path_factory.mktemp("fmu")
    cache = str(d / "cache")
    settings = RTISettings(codegen_dir=cache, horizon=5, qp_solver="daqp", qp_form="condensed")
    model = to_casadi(PMSMNominal(PARAMS))
    c = write_controller_fmu(model, settings, d / "c.fmu", drive=PARAMS)
    m = write_plant_fmu(model, d / "m.fmu", params=PARAMS, ts=TS, delay_steps=1,
                        name="datasheet")
    return {"c": c, "m": m, "cu": extract(str(c)), "mu": extract(str(m)), "dir": d,
            "settings": settings, "model": model}


def _refs(n, hold=100):
    return np.array([REFERENCE_STEPS[(k // hold) % len(REFERENCE_STEPS)] for k in range(n)])


def _library_loop(built, refs):
    """The library (through its Python wrapper) against the harness's plant (main.c's
    plant_sample: the circle, one sample of delay, plant_F): currents before each step,
    commands."""
    ctrl = CompiledRTIController(built["model"], for_drive(built["settings"], PARAMS),
                                 PARAMS.u_max, PARAMS.i_max)
    F = plant_function(built["model"], TS)
    x, pending, xs, us = np.zeros(2), np.zeros(2), [], []
    for ref in refs:
        xs.append(x.copy())
        u = ctrl.step(x, ref, np.array([W_NOM])).u
        us.append(u)
        v = u.copy()
        nrm = float(np.hypot(v[0], v[1]))
        if nrm > PARAMS.u_max:
            v *= PARAMS.u_max / nrm
        applied, pending = pending, v
        x = np.asarray(F(x, np.r_[applied, W_NOM])).ravel()
    return np.array(xs), np.array(us)


def _fmu_loop(built, refs):
    """The master of the harness: the controller FMU, then the plant FMU, each sample."""
    ctl = Slave(built["c"], built["cu"], "controller")
    plant = Slave(built["m"], built["mu"], "plant")
    xs, us, statuses = [], [], []
    i = plant.get("i_d", "i_q")
    for k, ref in enumerate(refs):
        t = k * TS
        xs.append(i)
        ctl.set(i_d=i[0], i_q=i[1], omega_e=W_NOM, i_d_ref=ref[0], i_q_ref=ref[1])
        statuses.append((ctl.step(t), ctl.get("status")[0]))
        v = ctl.get("v_d", "v_q")
        us.append(v)
        plant.set(v_d=v[0], v_q=v[1], omega_e=W_NOM)
        statuses.append((plant.step(t), plant.get("status")[0]))
        i = plant.get("i_d", "i_q")
    ctl.close()
    plant.close()
    return np.array(xs), np.array(us), statuses


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_fmpy_validates_both_fmus(built):
    assert validate_fmu(str(built["c"])) == []
    assert validate_fmu(str(built["m"])) == []
    md = read_model_description(str(built["c"]))
    cs = md.coSimulation
    assert not cs.canHandleVariableCommunicationStepSize
    assert float(md.defaultExperiment.stepSize) == TS
    units = {v.name: v.unit for v in md.modelVariables}
    assert units["i_d"] == "A" and units["v_q"] == "V" and units["omega_e"] == "rad/s"
    ranges = {v.name: (float(v.min), float(v.max)) for v in md.modelVariables
              if v.causality == "input"}
    assert ranges["u_dc"] == (0.0, 1.5 * PARAMS.u_dc)


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_closed_loop_matches_the_library_and_the_harness_plant(built):
    refs = _refs(300)
    x_lib, u_lib = _library_loop(built, refs)
    x_fmu, u_fmu, statuses = _fmu_loop(built, refs)
    assert all(s == (OK, 0) for s in statuses)
    assert np.max(np.abs(x_fmu - x_lib)) <= 1e-9
    assert np.max(np.abs(u_fmu - u_lib)) <= 1e-9
    # a working loop is compared: each hold halves its error at least (the field-weakening
    # ones are not reached), the first is met
    err = np.linalg.norm(x_lib - refs, axis=1)
    assert np.all(err[99::100] < 0.5 * err[::100]) and err[99] < 1e-6


@pytest.mark.slow
def test_closed_loop_matches_the_harness_rmse(built, tmp_path):
    """The harness of ``codegen`` (main.c, its plant, REFERENCE_STEPS held 200 samples) for
    the same controller prints the RMSE of the FMUs' closed loop."""
    lib = write_library(built["model"], built["settings"], tmp_path / "lib", params=PARAMS,
                        yardstick=False)
    subprocess.run(["sh", str(lib / "build.sh")], check=True, capture_output=True)
    n = 400
    res = subprocess.run([str(lib / "closed_loop"), str(n), "0"], check=True,
                         capture_output=True, text=True)
    last = dict(kv.split("=") for kv in res.stdout.strip().splitlines()[-1].split())
    refs = _refs(n, hold=200)
    x_fmu, _, statuses = _fmu_loop(built, refs)
    rmse = float(np.sqrt(np.mean(np.sum((x_fmu - refs) ** 2, axis=1))))
    assert abs(rmse - float(last["rmse_A"])) <= 1e-9  # printed to 1e-9 A
    assert all(s == (OK, 0) for s in statuses)


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_simulate_fmu_on_recorded_inputs_gives_the_librarys_voltages(built):
    refs = _refs(200)
    x_lib, u_lib = _library_loop(built, refs)
    n = len(refs)
    sig = np.zeros(n, dtype=[("time", float), ("i_d", float), ("i_q", float),
                             ("omega_e", float), ("i_d_ref", float), ("i_q_ref", float),
                             ("u_dc", float)])
    sig["time"] = np.arange(n) * TS
    sig["i_d"], sig["i_q"] = x_lib[:, 0], x_lib[:, 1]
    sig["omega_e"], sig["u_dc"] = W_NOM, PARAMS.u_dc
    sig["i_d_ref"], sig["i_q_ref"] = refs[:, 0], refs[:, 1]
    res = simulate_fmu(str(built["c"]), input=sig, output=["v_d", "v_q", "status"],
                       stop_time=n * TS, output_interval=TS)
    # the output at t_{k+1} is the command of the step from t_k
    got = np.column_stack([res["v_d"], res["v_q"]])[1:]
    assert got.shape == u_lib.shape
    assert np.max(np.abs(got - u_lib)) <= 1e-9
    assert np.all(res["status"][1:] == 0)


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_nan_and_out_of_range_inputs_give_a_status_and_a_warning(built):
    ctl = Slave(built["c"], built["cu"])
    ctl.set(i_d_ref=-50.0, i_q_ref=100.0, omega_e=W_NOM)
    for k in range(5):
        assert ctl.step(k * TS) == OK
    v = ctl.get("v_d", "v_q")
    ctl.set(i_d=float("nan"))
    assert ctl.step(5 * TS) == WARNING
    assert ctl.get("status")[0] == -1 and ctl.get("v_d", "v_q") == v  # the command holds
    assert any(s == WARNING and "status -1" in m for s, m in ctl.log)
    ctl.set(i_d=0.0, u_dc=0.0)
    assert ctl.step(6 * TS) == WARNING and ctl.get("status")[0] == -6
    ctl.set(u_dc=PARAMS.u_dc, omega_e=10 * PARAMS.omega_e_max)  # beyond the declared range
    assert ctl.step(7 * TS) == WARNING
    status, out, screened = ctl.get("status", "out_of_range", "speed_implausible")
    assert status >= 0 and out and screened  # the speed screen replaced it
    ctl.set(omega_e=W_NOM)
    assert ctl.step(8 * TS) == OK and not ctl.get("out_of_range")[0]
    with pytest.raises(FMICallException):  # another step size: fmi2Error
        ctl.step(9 * TS, h=2 * TS)
    assert ctl.step(9 * TS) == OK  # and the instance goes on
    ctl.close()
    plant = Slave(built["m"], built["mu"])
    plant.set(v_d=float("inf"))
    assert plant.step(0.0) == WARNING and plant.get("status")[0] == -1
    assert plant.get("i_d", "i_q") == [0.0, 0.0]
    plant.close()


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_a_refused_parameter_is_named_in_the_log(built):
    ctl = Slave(built["c"], built["cu"])
    ctl.fmu.reset()
    with pytest.raises(FMICallException):  # within its declared 0..1, but the library's
        ctl.start(disturbance_gain=0.0)     # rule is (0, 1]: icndm_rti_init refuses it
    assert any(s == 3 and "(disturbance_gain: expected in (0, 1])" in m
               for s, m in ctl.log), ctl.log
    ctl.fmu.freeInstance()


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_extreme_inputs_never_fail_a_step(built):
    """Seeded draws of NaN, inf, huge, zero and negative values on every input: each step is
    fmi2OK or fmi2Warning, the commands stay finite, inside the sample's circle, or hold."""
    rng = np.random.default_rng(11)
    odd = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 0.0, -5.0, 1e6]
    ctl = Slave(built["c"], built["cu"], "fuzz")
    names = ("i_d", "i_q", "omega_e", "i_d_ref", "i_q_ref", "u_dc")
    seen, last = set(), [0.0, 0.0]
    for k in range(300):
        vals = {n: (rng.choice(odd) if rng.random() < 0.3 else rng.normal(0.0, 100.0))
                for n in names}
        if rng.random() < 0.5:
            vals["u_dc"] = PARAMS.u_dc
        ctl.set(**vals)
        assert ctl.step(k * TS) in (OK, WARNING)
        v_d, v_q, status = ctl.get("v_d", "v_q", "status")
        seen.add(status)
        if status >= 0:  # a stepped sample: inside this sample's circle
            assert np.hypot(v_d, v_q) <= vals["u_dc"] / np.sqrt(3.0) * (1 + 1e-9)
        else:  # a refused one: the command holds
            assert [v_d, v_q] == last
        assert np.isfinite([v_d, v_q]).all()
        last = [v_d, v_q]
    assert {-1, -6, 0} <= seen  # refused and stepped samples both occurred
    ctl.close()


def _run(slave, data, t0=0):
    out = []
    for k, (y, ref) in enumerate(data):
        slave.set(i_d=y[0], i_q=y[1], omega_e=W_NOM, i_d_ref=ref[0], i_q_ref=ref[1])
        assert slave.step((t0 + k) * TS) == OK
        out.append(slave.get("v_d", "v_q", "disturbance_d", "disturbance_q"))
    return np.array(out)


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_two_instances_are_independent_and_a_reset_starts_afresh(built):
    rng = np.random.default_rng(3)
    da = [(rng.normal(0, 20, 2), (-20.0, 50.0)) for _ in range(30)]
    db = [(rng.normal(40, 20, 2), (-60.0, 150.0)) for _ in range(30)]
    alone_a = _run(Slave(built["c"], built["cu"], "x"), da)
    alone_b = _run(Slave(built["c"], built["cu"], "y"), db)
    assert np.max(np.abs(alone_a - alone_b)) > 1.0  # the data differ, so the runs do
    a, b = Slave(built["c"], built["cu"], "a"), Slave(built["c"], built["cu"], "b")
    ua, ub = [], []
    for k in range(30):  # interleaved in one process, one binary
        ua.append(_run(a, da[k:k + 1], k)[0])
        ub.append(_run(b, db[k:k + 1], k)[0])
    assert np.array_equal(np.array(ua), alone_a) and np.array_equal(np.array(ub), alone_b)
    _run(a, db[:17])  # mid-run: a reset, then a fresh start
    a.fmu.reset()
    a.start()
    assert np.array_equal(_run(a, da), alone_a)
    for s in (a, b):
        s.close()


@pytest.mark.slow  # the module's FMUs compile (about 10 s of CPU, once)
def test_the_sources_rebuild_into_the_same_fmu(built, tmp_path):
    d = tmp_path / "rebuilt"
    shutil.copytree(built["cu"], d)
    root = ET.parse(d / "modelDescription.xml").getroot()
    ident = root.find("CoSimulation").get("modelIdentifier")
    files = [f.get("name") for f in root.iter("File")]
    so = d / "binaries" / "linux64" / f"{ident}.so"
    so.unlink()
    # what an importing tool does: compile <SourceFiles> (-O0: the same IEEE arithmetic)
    subprocess.run(["cc", "-O0", "-ffp-contract=off", "-fPIC", "-shared",
                    f"-I{d / 'sources'}", *(str(d / "sources" / f) for f in files),
                    "-o", str(so), "-lm"], check=True)
    rng = np.random.default_rng(5)
    data = [(rng.normal(0, 20, 2), (-50.0, 100.0)) for _ in range(20)]
    assert np.array_equal(_run(Slave(built["c"], d, "r"), data),
                          _run(Slave(built["c"], built["cu"], "o"), data))
    assert (d / "sources" / "build.sh").is_file()


@pytest.mark.slow
def test_the_learned_plant_fmu_steps_the_exported_model(root, tmp_path):
    """``fmu MODEL --plant``: the learned model's RK4 step (the exported CasADi step) behind
    the circle, without delay here."""
    out = tmp_path / "learned.fmu"
    assert main(["fmu", "models/pmsm_icndm_small", "--plant", "--out", str(out)]) == 0
    assert validate_fmu(str(out)) == []
    from icndm_mpc.training import load_model

    pm = to_casadi(load_model(root / "models" / "pmsm_icndm_small").double())
    F = pm.discrete(TS)
    plant = Slave(out, extract(str(out)), "learned", delay_steps=0, i_d0=-20.0, i_q0=40.0)
    rng = np.random.default_rng(2)
    x = np.array([-20.0, 40.0])
    for k in range(20):
        v = rng.uniform(-60.0, 60.0, 2)
        plant.set(v_d=v[0], v_q=v[1], omega_e=W_NOM)
        assert plant.step(k * TS) == OK
        x = np.asarray(F(x, np.r_[v, W_NOM])).ravel()
        assert np.allclose(plant.get("i_d", "i_q"), x, rtol=0.0, atol=1e-9)
        assert plant.get("v_d_applied", "v_q_applied") == list(v)
    assert np.ptp(x) > 1.0  # the currents moved
    plant.close()


@pytest.mark.slow
def test_the_docs_commands_write_their_fmus(root, tmp_path, monkeypatch):
    # docs/fmu.md's commands verbatim, in an empty folder: each writes the FMU it names, of
    # the kind it names (the controller's inputs are the currents and their references, a
    # plant's the voltages), and fmpy validates it
    monkeypatch.chdir(tmp_path)
    commands = doc_commands(root / "docs" / "fmu.md", "fmu-commands")
    assert commands and all(c[:2] == ["icndm-mpc", "fmu"] for c in commands)
    for argv in commands:
        assert main(argv[1:]) == 0, argv
        out = tmp_path / argv[argv.index("--out") + 1]
        assert validate_fmu(str(out)) == []
        inputs = {v.name for v in read_model_description(str(out)).modelVariables
                  if v.causality == "input"}
        assert ("v_d" in inputs) == ("--plant" in argv), (argv, sorted(inputs))


def test_the_write_is_atomic(tmp_path, monkeypatch):
    model = to_casadi(PMSMNominal(PARAMS))
    out = tmp_path / "m.fmu"
    out.write_bytes(b"old")

    def fail(*a, **k):
        raise ExportError("fmu: no compiler")

    monkeypatch.setattr(fmu_package, "compile_binary", fail)
    with pytest.raises(ExportError):
        write_plant_fmu(model, out, params=PARAMS, ts=TS)
    assert out.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["m.fmu"]
    monkeypatch.undo()
    write_plant_fmu(model, out, params=PARAMS, ts=TS)
    with zipfile.ZipFile(out) as z:
        assert "binaries/linux64/icndm_plant.so" in z.namelist()


def test_cli_refuses_bad_input_in_one_line(tmp_path, capsys, root):
    rti = (root / "controllers" / "rti.toml").read_text()
    osqp = tmp_path / "osqp.toml"
    osqp.write_text(rti.replace('qp_solver = "daqp"', 'qp_solver = "osqp"'))
    fast = tmp_path / "fast_rti.toml"
    fast.write_text(rti.replace("ts = 1e-4", "ts = 5e-5"))
    motor = tmp_path / "fast.toml"
    motor.write_text((root / "motors" / "default.toml").read_text()
                     .replace("ts = 1e-4", "ts = 5e-5"))
    for argv, words in (
        (["fmu", "nosuchmodel", "--out", str(tmp_path / "a.fmu")], "MODEL"),
        (["fmu", "nominal", "--controller", str(osqp), "--out", str(tmp_path / "a.fmu")],
         "qp_solver"),
        (["fmu", "models/pmsm_icndm_small", "--motor", str(motor), "--out",
          str(tmp_path / "a.fmu")], "ts = 0.0001 s"),
        (["fmu", "nominal", "--controller", str(fast), "--out", str(tmp_path / "a.fmu")],
         "got ts = 5e-05 s"),
        (["fmu", "nominal", "--out", str(tmp_path / "a.zip")], "NAME.fmu"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, err
    assert list(tmp_path.glob("*.fmu")) == []
