"""Tests of the BoxFriction FMU, its Python reference and the fmpy wrapper."""

from __future__ import annotations

import dataclasses
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from kinopush.fmu import build as fbuild
from kinopush.fmu.friction import (
    GL_W, GL_X, INPUT_NAMES, OUTPUT_NAMES, FmuFriction, FmuInterfaceError,
    FrictionConfigError, FrictionParams, bench_friction, read_reference, reference_friction,
)

TOL = 1e-9


@pytest.fixture(scope="session")
def fmu_path() -> Path:
    return fbuild.ensure_fmu()


def _random_params(rng) -> FrictionParams:
    mu_s = rng.uniform(0.05, 2.0)
    return FrictionParams(
        mu_s=mu_s, mu_k=rng.uniform(0.01, 1.0) * mu_s, v_stribeck=rng.uniform(1e-3, 0.5),
        v_eps=10 ** rng.uniform(-5, -1), c_visc=rng.choice([0.0, rng.uniform(0, 50)]),
        length=rng.uniform(0.05, 2.0), width=rng.uniform(0.05, 2.0), height=rng.uniform(0.05, 2.0))


def _random_inputs(rng, n):
    def vel(scale):
        v = rng.uniform(-scale, scale, n)
        kind = rng.integers(0, 4, n)
        v[kind == 0] = 0.0                                   # exactly zero
        tiny = kind == 1
        v[tiny] = rng.choice([-1, 1], tiny.sum()) * 10 ** rng.uniform(-12, -3, tiny.sum())
        return v
    return vel(2.0), vel(2.0), vel(3.0), rng.uniform(0.0, 300.0, n)


# --- the FMU as such ---------------------------------------------------------------------

def test_validate_fmu(fmu_path):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu_path)) == []
    names = set(zipfile.ZipFile(fmu_path).namelist())
    assert {"modelDescription.xml", "binaries/linux64/BoxFriction.so",
            "sources/box_friction.c"} <= names


def test_simulate_fmu_matches_reference_file(fmu_path):
    from fmpy import simulate_fmu

    ref = read_reference()
    assert len(ref) == 201
    inp = np.zeros(len(ref), dtype=[(n, float) for n in ("time", *INPUT_NAMES)])
    for n in inp.dtype.names:
        inp[n] = ref[n]
    res = simulate_fmu(str(fmu_path), start_time=0.0, stop_time=2.0, output_interval=0.01,
                       input=inp, output=list(OUTPUT_NAMES))
    assert len(res) == len(ref)
    np.testing.assert_allclose(res["time"], ref["time"], atol=1e-12)
    # fmpy's CS master samples outputs at t_{k+1} after stepping with the inputs of t_k
    for n in OUTPUT_NAMES:
        np.testing.assert_allclose(res[n][0], ref[n][0], rtol=TOL, atol=TOL)
        np.testing.assert_allclose(res[n][1:], ref[n][:-1], rtol=TOL, atol=TOL, err_msg=n)


def test_reference_file_is_current():
    """The committed CSV equals what the reference implementation produces now."""
    ref = read_reference()
    out = reference_friction(vx=ref["vx"], vy=ref["vy"], wz=ref["wz"], fn=ref["fn"],
                             params=FrictionParams())
    for n, o in zip(OUTPUT_NAMES, out):
        np.testing.assert_allclose(o, ref[n], rtol=1e-12, atol=1e-12)


def test_fmu_matches_python_reference_random(fmu_path):
    rng = np.random.default_rng(12345)
    n_sets, n_per = 10, 100                                  # 1000 inputs, 10 param sets
    worst = 0.0
    for _ in range(n_sets):
        params = _random_params(rng)
        vx, vy, wz, fn = _random_inputs(rng, n_per)
        ref = np.column_stack(reference_friction(vx=vx, vy=vy, wz=wz, fn=fn, params=params))
        with FmuFriction(path=fmu_path, params=params, dt=1e-3) as fr:
            got = np.array([fr.compute(vx=vx[k], vy=vy[k], wz=wz[k], fn=fn[k], t=k * 1e-3)
                            for k in range(n_per)])
        np.testing.assert_allclose(got, ref, rtol=TOL, atol=TOL)
        worst = max(worst, float(np.max(np.abs(got - ref))))
    assert worst < TOL


def test_scalar_reference_equals_vectorised():
    p = FrictionParams()
    vec = reference_friction(vx=np.array([0.3, 0.0]), vy=np.array([-0.1, 0.0]),
                             wz=np.array([0.5, 0.0]), fn=np.array([100.0, 50.0]), params=p)
    sc = reference_friction(vx=0.3, vy=-0.1, wz=0.5, fn=100.0, params=p)
    assert isinstance(sc[0], float)
    np.testing.assert_allclose([v[0] for v in vec], sc, rtol=1e-14, atol=1e-14)
    assert [v[1] for v in vec] == [0.0] * 5                  # at rest: no friction


def test_quadrature_constants_are_gauss_legendre():
    x, w = np.polynomial.legendre.leggauss(8)
    np.testing.assert_allclose(GL_X, x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(GL_W, w, rtol=0, atol=1e-15)
    c_src = (fbuild.SRC_DIR / "sources" / "box_friction.c").read_text()
    for v in (*GL_X, *GL_W):                                 # same literals in C
        assert f"{v:.17g}" in c_src


def test_param_defaults_match_model_description(fmu_path):
    from fmpy import read_model_description

    md = read_model_description(str(fmu_path))
    by_name = {v.name: v for v in md.modelVariables}
    for f in dataclasses.fields(FrictionParams):
        v = by_name[f.name]
        assert v.causality == "parameter" and v.variability in ("fixed", "tunable")
        assert float(v.start) == getattr(FrictionParams(), f.name)


# --- physics -----------------------------------------------------------------------------

@pytest.mark.parametrize("use_fmu", [False, True])
def test_physical_sanity(fmu_path, use_fmu):
    p = FrictionParams(mu_s=0.8, mu_k=0.5, v_stribeck=0.05, v_eps=1e-3, c_visc=4.0,
                       length=0.6, width=0.4, height=0.5)
    fr = FmuFriction(path=fmu_path, params=p, dt=1e-3) if use_fmu else None

    def f(vx, vy, wz, fn):
        if fr is not None:
            return fr.compute(vx=vx, vy=vy, wz=wz, fn=fn, t=0.0)
        return np.array(reference_friction(vx=vx, vy=vy, wz=wz, fn=fn, params=p))

    try:
        fn = 200.0
        # large sliding speed: |F| -> mu_k fn + c |v|, opposing the velocity
        for ang in np.linspace(0, 2 * np.pi, 7):
            v = 5.0 * np.array([np.cos(ang), np.sin(ang)])
            fx, fy, mx, my, mz = f(v[0], v[1], 0.0, fn)
            F = np.array([fx, fy])
            assert np.linalg.norm(F) == pytest.approx(p.mu_k * fn + p.c_visc * 5.0, rel=1e-6)
            np.testing.assert_allclose(F / np.linalg.norm(F), -v / 5.0, atol=1e-12)
            assert abs(mz) < 1e-9
        # Stribeck: at slow sliding (>> v_eps, << v_stribeck) the coefficient approaches mu_s
        fx = f(0.01, 0.0, 0.0, fn)[0]
        assert -fx / fn > 0.95 * p.mu_s and -fx / fn < p.mu_s
        # force opposes velocity for random combined motion
        rng = np.random.default_rng(3)
        for _ in range(50):
            vx, vy, wz = rng.uniform(-1, 1, 3)
            fx, fy, mx, my, mz = f(vx, vy, wz, fn)
            assert fx * vx + fy * vy + mz * wz < 0          # dissipative
            assert mx == pytest.approx(0.5 * p.height * fy, rel=1e-12, abs=1e-12)
            assert my == pytest.approx(-0.5 * p.height * fx, rel=1e-12, abs=1e-12)
        # pure rotation: no net force, moment opposing wz
        for wz in (-2.0, -0.01, 0.3, 4.0):
            fx, fy, mx, my, mz = f(0.0, 0.0, wz, fn)
            assert abs(fx) < 1e-9 and abs(fy) < 1e-9 and abs(mx) < 1e-9 and abs(my) < 1e-9
            assert mz * wz < 0
        # fast spin: Mz -> -mu_k * fn * mean |r| - c * wz * mean |r|^2 (uniform footprint)
        wz = 1e3
        mz = f(0.0, 0.0, wz, fn)[4]
        L, W = p.length, p.width
        xs = np.linspace(-L / 2, L / 2, 801)
        ys = np.linspace(-W / 2, W / 2, 801)
        X, Y = np.meshgrid(xs, ys)
        mean_r = np.trapezoid(np.trapezoid(np.hypot(X, Y), xs, axis=1), ys) / (L * W)
        expected = -p.mu_k * fn * mean_r - p.c_visc * wz * (L * L + W * W) / 12
        assert mz == pytest.approx(expected, rel=2e-3)
        # at rest / no contact
        assert np.all(f(0.0, 0.0, 0.0, fn) == 0.0)
        assert np.all(f(1.0, -1.0, 0.5, 0.0)[:2] * [1.0, -1.0] < 0)  # only viscous left
        np.testing.assert_allclose(f(0.3, 0.1, 0.2, -50.0), f(0.3, 0.1, 0.2, 0.0), atol=0)
    finally:
        if fr is not None:
            fr.close()


# --- parameter validation ----------------------------------------------------------------

@pytest.mark.parametrize("field,value", [
    ("mu_k", -0.1), ("mu_s", -1.0), ("mu_s", 0.0), ("mu_s", 2.5), ("v_stribeck", 0.0),
    ("v_eps", -1e-3), ("c_visc", -0.5), ("length", -1.0), ("width", 0.0), ("height", -0.2),
    ("mu_k", 0.7), ("mu_k", float("nan")), ("c_visc", "1"),
])
def test_friction_params_reject(field, value):
    with pytest.raises(FrictionConfigError) as ei:
        FrictionParams(**{field: value})               # default mu_s = 0.6, so mu_k=0.7 is bad
    e = ei.value
    assert isinstance(e, ValueError)
    assert e.field == field and e.allowed
    assert field in str(e)


def _raw_slave(fmu_path, tmp_path, messages):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, \
        fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
    from fmpy import calloc, free

    md = read_model_description(str(fmu_path))
    d = extract(str(fmu_path), unzipdir=str(tmp_path / "raw"))
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(lambda env, inst, st, cat, msg: messages.append(msg.decode()))
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=d, modelIdentifier="BoxFriction")
    fmu.instantiate(callbacks=cb)
    return fmu, {v.name: v.valueReference for v in md.modelVariables}


def test_fmu_itself_rejects_negative_mu_k(fmu_path, tmp_path):
    from fmpy.fmi1 import FMICallException

    messages: list[str] = []
    fmu, vr = _raw_slave(fmu_path, tmp_path, messages)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        with pytest.raises(FMICallException) as ei:
            fmu.setReal([vr["mu_k"]], [-0.1])
        assert ei.value.status == 3                          # fmi2Error
        assert any("mu_k" in m for m in messages), messages
        assert fmu.getReal([vr["mu_k"]]) == [0.5]            # unchanged
        # coupled constraint mu_k <= mu_s is enforced when leaving initialisation
        fmu.setReal([vr["mu_k"]], [0.9])
        with pytest.raises(FMICallException):
            fmu.exitInitializationMode()
        assert "mu_k" in messages[-1]
    finally:
        fmu.freeInstance()


def test_fmu_rejects_parameter_after_init_and_bad_inputs(fmu_path, tmp_path):
    from fmpy.fmi1 import FMICallException

    messages: list[str] = []
    fmu, vr = _raw_slave(fmu_path, tmp_path, messages)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        with pytest.raises(FMICallException):
            fmu.setReal([vr["height"]], [1.0])             # variability fixed
        with pytest.raises(FMICallException):
            fmu.setReal([vr["vx"]], [float("nan")])
        with pytest.raises(FMICallException):
            fmu.setReal([vr["fx"]], [1.0])                  # output
        # get recomputes for the current inputs without a doStep
        fmu.setReal([vr["vx"], vr["fn"]], [2.0, 100.0])
        fx = fmu.getReal([vr["fx"]])[0]
        assert fx == pytest.approx(reference_friction(vx=2.0, vy=0, wz=0, fn=100.0,
                                                      params=FrictionParams())[0], rel=1e-12)
    finally:
        fmu.freeInstance()


def test_fmu_friction_reports_fmu_rejection(fmu_path):
    bad = FrictionParams()
    object.__setattr__(bad, "mu_k", -0.1)                  # bypass Python validation
    with pytest.raises(FrictionConfigError) as ei:
        FmuFriction(path=fmu_path, params=bad, dt=1e-3)
    assert ei.value.field == "mu_k"
    assert "FMU rejected" in str(ei.value) and "mu_k" in str(ei.value)
    assert "allowed range" in str(ei.value)                # the FMU's own log message


# --- interface checks --------------------------------------------------------------------

def test_fmu_friction_missing_file(tmp_path):
    with pytest.raises(FmuInterfaceError, match="missing file"):
        FmuFriction(path=tmp_path / "nope.fmu", params=FrictionParams(), dt=1e-3)


def test_fmu_friction_not_a_zip(tmp_path):
    p = tmp_path / "fake.fmu"
    p.write_text("not a zip")
    with pytest.raises(FmuInterfaceError, match="not an FMU"):
        FmuFriction(path=p, params=FrictionParams(), dt=1e-3)
    z = tmp_path / "empty.fmu"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("hello.txt", "x")
    with pytest.raises(FmuInterfaceError, match="modelDescription.xml"):
        FmuFriction(path=z, params=FrictionParams(), dt=1e-3)


def _rewrite_md(src: Path, dst: Path, fn) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = fn(data.decode()).encode()
            zout.writestr(item, data)


def test_fmu_friction_missing_variable(fmu_path, tmp_path):
    dst = tmp_path / "renamed.fmu"
    _rewrite_md(fmu_path, dst, lambda s: s.replace('name="mu_k"', 'name="mu_kin"'))
    with pytest.raises(FmuInterfaceError, match=r"missing variables: mu_k\b"):
        FmuFriction(path=dst, params=FrictionParams(), dt=1e-3)


def test_fmu_friction_wrong_causality(fmu_path, tmp_path):
    dst = tmp_path / "causality.fmu"
    _rewrite_md(fmu_path, dst, lambda s: s.replace(
        'name="vy" valueReference="1" causality="input"', 'name="vy" valueReference="1" causality="local"'))
    with pytest.raises(FmuInterfaceError, match=r"wrong variables: vy"):
        FmuFriction(path=dst, params=FrictionParams(), dt=1e-3)


def test_fmu_friction_not_cosimulation(fmu_path, tmp_path):
    dst = tmp_path / "me.fmu"
    _rewrite_md(fmu_path, dst, lambda s: s.replace("<CoSimulation", "<ModelExchange")
                .replace("</CoSimulation>", "</ModelExchange>")
                .replace('canHandleVariableCommunicationStepSize="true"', "")
                .replace('canInterpolateInputs="false"', "").replace('maxOutputDerivativeOrder="0"', "")
                .replace('canRunAsynchronuously="false"', ""))
    with pytest.raises(FmuInterfaceError, match="Co-Simulation"):
        FmuFriction(path=dst, params=FrictionParams(), dt=1e-3)


# --- build -------------------------------------------------------------------------------

@pytest.mark.slow  # builds the FMU twice
def test_stale_check_rebuilds(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(fbuild.SRC_DIR, src, ignore=shutil.ignore_patterns("build", "reference"))
    out = tmp_path / "out"
    p = fbuild.ensure_fmu(out_dir=out, src_dir=src)
    assert p == out / "BoxFriction.fmu" and p.is_file()
    m0 = p.stat().st_mtime_ns
    # up to date: no rebuild (also via build_fmu without force)
    assert fbuild.ensure_fmu(out_dir=out, src_dir=src).stat().st_mtime_ns == m0
    assert fbuild.build_fmu(out_dir=out, src_dir=src).stat().st_mtime_ns == m0
    assert not fbuild.is_stale(p, src)
    # touch a source (now) with the archive 10 s older, so the source is newer: rebuild
    c = src / "sources" / "box_friction.c"
    t_old = m0 - 10_000_000_000
    os.utime(p, ns=(t_old, t_old))
    c.touch()
    assert fbuild.is_stale(p, src)
    p2 = fbuild.ensure_fmu(out_dir=out, src_dir=src)
    m1 = p2.stat().st_mtime_ns
    assert m1 > t_old and not fbuild.is_stale(p2, src)
    assert fbuild.ensure_fmu(out_dir=out, src_dir=src).stat().st_mtime_ns == m1
    # modelDescription.xml is a build input too
    os.utime(p2, ns=(t_old, t_old))
    (src / "modelDescription.xml").touch()
    assert fbuild.ensure_fmu(out_dir=out, src_dir=src).stat().st_mtime_ns > t_old
    # force always rebuilds; missing archive rebuilds
    os.utime(p2, ns=(m1, m1))
    assert fbuild.build_fmu(out_dir=out, src_dir=src, force=True).stat().st_mtime_ns != m1
    p2.unlink()
    assert fbuild.ensure_fmu(out_dir=out, src_dir=src).is_file()


def test_cli(tmp_path, capsys):
    assert fbuild.main(["build", "--out-dir", str(tmp_path)]) == 0
    assert "built" in capsys.readouterr().out
    assert fbuild.main(["--out-dir", str(tmp_path)]) == 0
    assert "up to date" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
def test_sources_build_with_fmpy(fmu_path, tmp_path):
    from fmpy.build import build_platform_binary

    d = tmp_path / "unz"
    zipfile.ZipFile(fmu_path).extractall(d)
    so = d / "binaries" / "linux64" / "BoxFriction.so"
    so.unlink()
    (tmp_path / "cmake").mkdir()
    build_platform_binary(str(d), build_dir=str(tmp_path / "cmake"))
    assert so.is_file()


def test_compute_after_close_raises(fmu_path):
    from kinopush.fmu.friction import FmuRuntimeError

    fr = FmuFriction(path=fmu_path, params=FrictionParams(), dt=1e-3)
    assert fr.compute(vx=0.0, vy=0.0, wz=0.0, fn=10.0, t=0.0).shape == (5,)
    fr.close()
    fr.close()                                               # idempotent
    with pytest.raises(FmuRuntimeError):
        fr.compute(vx=0.0, vy=0.0, wz=0.0, fn=10.0, t=0.0)


def test_bench_reports_both_backends():
    # speed itself is a benchmark figure (kinopush bench fmu), not a timed test
    res = bench_friction(n=200)
    assert res["n"] == 200
    assert res["fmu"]["median_us"] > 0 and res["reference"]["median_us"] > 0
