"""Box-ground friction: Python reference implementation and fast FMU wrapper.

``reference_friction`` is the numpy twin of ``box_friction/sources/box_friction.c``
(same equations, same 8 x 8 Gauss-Legendre quadrature; see ``box_friction/README.md``).
``FmuFriction`` drives any FMI 2.0 Co-Simulation FMU with the BoxFriction interface
through fmpy, with cached value references and preallocated ctypes buffers so a call
costs a few microseconds.
"""

from __future__ import annotations

import ctypes
import json
import math
import shutil
import statistics
import time
import zipfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from kinopush import SHARE_DIR

import numpy as np

__all__ = [
    "FrictionConfigError", "FmuInterfaceError", "FmuRuntimeError", "FrictionParams",
    "reference_friction", "FmuFriction", "bench_friction", "reference_trajectory",
    "write_reference", "REFERENCE_DIR", "INPUT_NAMES", "OUTPUT_NAMES", "PARAM_NAMES",
]

INPUT_NAMES = ("vx", "vy", "wz", "fn")
OUTPUT_NAMES = ("fx", "fy", "mx", "my", "mz")
PARAM_NAMES = ("mu_s", "mu_k", "v_stribeck", "v_eps", "c_visc", "length", "width", "height")
REFERENCE_DIR = SHARE_DIR / "fmu" / "box_friction" / "reference"

# 8-point Gauss-Legendre rule on [-1, 1]; the very same literals are in box_friction.c.
QUAD_N = 8
GL_X = np.array([
    -0.96028985649753618, -0.79666647741362673, -0.52553240991632899, -0.18343464249564978,
    0.18343464249564978, 0.52553240991632899, 0.79666647741362673, 0.96028985649753618])
GL_W = np.array([
    0.10122853629037706, 0.22238103445337443, 0.31370664587788688, 0.36268378337836166,
    0.36268378337836166, 0.31370664587788688, 0.22238103445337443, 0.10122853629037706])
# tensor grid, flattened with the x index outer (as the C loops): 64 points
_XI = np.repeat(GL_X, QUAD_N)          # normalised x in [-1, 1]
_ETA = np.tile(GL_X, QUAD_N)           # normalised y in [-1, 1]
_A = 0.25 * np.outer(GL_W, GL_W).ravel()  # area fraction of each point, sums to 1


class FrictionConfigError(ValueError):
    """A friction parameter is out of its allowed range."""

    def __init__(self, field: str, value: object, allowed: str, detail: str | None = None):
        self.field = field
        self.value = value
        self.allowed = allowed
        msg = f"friction parameter {field}={value!r} is invalid: allowed {allowed}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class FmuInterfaceError(ValueError):
    """The file is not a usable friction FMU (missing, not an FMU, wrong interface)."""


class FmuRuntimeError(RuntimeError):
    """An FMI call of the friction FMU returned an error status."""


@dataclass(frozen=True)
class FrictionParams:
    """Friction model parameters (defaults equal the FMU's start values)."""

    mu_s: float = 0.6        # static coefficient, 0 < mu_s <= 2
    mu_k: float = 0.5        # kinetic coefficient, 0 < mu_k <= mu_s
    v_stribeck: float = 0.05  # [m/s] > 0
    v_eps: float = 1e-3      # [m/s] > 0, Coulomb regularisation
    c_visc: float = 5.0      # [N s/m] >= 0, whole footprint
    length: float = 0.5      # [m] footprint along box x, > 0
    width: float = 0.4       # [m] footprint along box y, > 0
    height: float = 0.4      # [m] box height (CoM at height/2), > 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise FrictionConfigError(f.name, v, "a real number")
            if not math.isfinite(float(v)):
                raise FrictionConfigError(f.name, v, "a finite number")
            object.__setattr__(self, f.name, float(v))
        checks = (
            ("mu_s", 0.0 < self.mu_s <= 2.0, "0 < mu_s <= 2"),
            ("mu_k", 0.0 < self.mu_k <= self.mu_s, f"0 < mu_k <= mu_s (mu_s={self.mu_s})"),
            ("v_stribeck", self.v_stribeck > 0.0, "v_stribeck > 0"),
            ("v_eps", self.v_eps > 0.0, "v_eps > 0"),
            ("c_visc", self.c_visc >= 0.0, "c_visc >= 0"),
            ("length", self.length > 0.0, "length > 0"),
            ("width", self.width > 0.0, "width > 0"),
            ("height", self.height > 0.0, "height > 0"),
        )
        for name, ok, allowed in checks:
            if not ok:
                raise FrictionConfigError(name, getattr(self, name), allowed)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def reference_friction(*, vx, vy, wz, fn, params: FrictionParams):
    """Friction wrench on the box, box frame, about the CoM: ``(fx, fy, mx, my, mz)``.

    Inputs may be scalars (floats are returned) or broadcastable arrays (arrays returned).
    Negative ``fn`` is treated as 0 (the ground cannot pull), as in the FMU.
    """
    p = params
    vx_, vy_, wz_, fn_ = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (vx, vy, wz, fn)))
    scalar = vx_.ndim == 0
    vx_, vy_, wz_ = vx_[..., None], vy_[..., None], wz_[..., None]
    fn_ = np.maximum(fn_, 0.0)[..., None]
    x = (0.5 * p.length) * _XI
    y = (0.5 * p.width) * _ETA
    sx = vx_ - wz_ * y
    sy = vy_ + wz_ * x
    s2 = sx * sx + sy * sy
    r = np.sqrt(s2) / p.v_stribeck
    mu = p.mu_k + (p.mu_s - p.mu_k) * np.exp(-r * r)
    g = _A * (fn_ * mu / np.sqrt(s2 + p.v_eps * p.v_eps) + p.c_visc)
    tx = -g * sx
    ty = -g * sy
    fx = tx.sum(axis=-1)
    fy = ty.sum(axis=-1)
    mz = (x * ty - y * tx).sum(axis=-1)
    mx = 0.5 * p.height * fy
    my = -0.5 * p.height * fx
    out = (fx, fy, mx, my, mz)
    if scalar:
        return tuple(float(o) for o in out)
    return out


# ---------------------------------------------------------------------------------------
# FMU wrapper
# ---------------------------------------------------------------------------------------

_EXPECTED_CAUSALITY = {
    **{n: "input" for n in INPUT_NAMES},
    **{n: "output" for n in OUTPUT_NAMES},
    **{n: "parameter" for n in PARAM_NAMES},
}


def _check_interface(path: Path):
    """Validate ``path`` as a BoxFriction-compatible FMU; return its model description."""
    from fmpy import read_model_description

    if not path.exists():
        raise FmuInterfaceError(f"friction FMU not found: missing file {path}")
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise FmuInterfaceError(f"{path} is not an FMU: not a zip archive")
    with zipfile.ZipFile(path) as zf:
        if "modelDescription.xml" not in zf.namelist():
            raise FmuInterfaceError(f"{path} is not an FMU: no modelDescription.xml in the archive")
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as e:  # malformed XML etc.
        raise FmuInterfaceError(f"{path} is not an FMU: unreadable modelDescription.xml ({e})") from e
    if md.fmiVersion != "2.0":
        raise FmuInterfaceError(f"{path}: FMI version {md.fmiVersion} unsupported (need 2.0)")
    if md.coSimulation is None:
        raise FmuInterfaceError(f"{path}: not a Co-Simulation FMU")
    by_name = {v.name: v for v in md.modelVariables}
    missing = [n for n in _EXPECTED_CAUSALITY if n not in by_name]
    wrong = [f"{n} (causality {by_name[n].causality!r}, type {by_name[n].type}; expected "
             f"{_EXPECTED_CAUSALITY[n]!r} Real)"
             for n in _EXPECTED_CAUSALITY
             if n in by_name and (by_name[n].causality != _EXPECTED_CAUSALITY[n]
                                  or by_name[n].type not in ("Real", "Float64"))]
    if missing or wrong:
        parts = []
        if missing:
            parts.append("missing variables: " + ", ".join(missing))
        if wrong:
            parts.append("wrong variables: " + "; ".join(wrong))
        raise FmuInterfaceError(f"{path}: friction FMU interface mismatch: " + "; ".join(parts))
    return md, by_name


class FmuFriction:
    """Evaluate friction through an FMI 2.0 CS FMU: one instance, reused every call.

    ``compute`` sets the 4 inputs, calls ``fmi2DoStep(t, dt)`` and reads the 5 outputs using
    the library's ctypes entry points with preallocated value-reference/value buffers.
    """

    def __init__(self, *, path: Path, params: FrictionParams, dt: float):
        from fmpy import extract
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackLoggerTYPE)
        from fmpy import calloc, free

        self._fmu = None
        self._c = None
        self._unzip_dir = None
        path = Path(path)
        if not isinstance(params, FrictionParams):
            raise TypeError("params must be a FrictionParams")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number, got {dt!r}")
        md, by_name = _check_interface(path)
        self.path = path
        self.params = params
        self.dt = float(dt)
        self.messages: list[str] = []

        # logger that records FMU messages (formatted by fmpy's native logger proxy)
        def _log(_env, _inst, status, _cat, message):
            self.messages.append(message.decode("utf-8", "replace") if message else "")

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(cb))
        except Exception:  # pragma: no cover - proxy missing: messages arrive unformatted
            pass
        self._callbacks = cb
        self._log_ref = _log

        self._unzip_dir = extract(str(path))
        try:
            fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                            modelIdentifier=md.coSimulation.modelIdentifier,
                            instanceName="box_friction")
            fmu.instantiate(callbacks=cb, loggingOn=False)
            self._fmu = fmu
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            for name in PARAM_NAMES:
                value = getattr(params, name)
                n_before = len(self.messages)
                try:
                    fmu.setReal([by_name[name].valueReference], [value])
                except Exception as e:
                    detail = " ".join(self.messages[n_before:]) or str(e)
                    raise FrictionConfigError(name, value, "the range accepted by the FMU",
                                              detail=f"FMU rejected it: {detail}") from e
            n_before = len(self.messages)
            try:
                fmu.exitInitializationMode()
            except Exception as e:
                detail = " ".join(self.messages[n_before:]) or str(e)
                raise FrictionConfigError("params", params, "values accepted by the FMU",
                                          detail=f"FMU rejected them: {detail}") from e
        except BaseException:
            self.close()
            raise

        # fast path: raw ctypes entry points + preallocated buffers
        VR = ctypes.c_uint
        dbl = ctypes.c_double
        self._in_vr = (VR * 4)(*(by_name[n].valueReference for n in INPUT_NAMES))
        self._out_vr = (VR * 5)(*(by_name[n].valueReference for n in OUTPUT_NAMES))
        self._in = (dbl * 4)()
        self._out = (dbl * 5)()
        self._out_np = np.ctypeslib.as_array(self._out)
        dll = fmu.dll
        self._c = fmu.component
        self._set = dll.fmi2SetReal
        self._set.argtypes = [ctypes.c_void_p, ctypes.POINTER(VR), ctypes.c_size_t, ctypes.POINTER(dbl)]
        self._set.restype = ctypes.c_int
        self._get = dll.fmi2GetReal
        self._get.argtypes = [ctypes.c_void_p, ctypes.POINTER(VR), ctypes.c_size_t, ctypes.POINTER(dbl)]
        self._get.restype = ctypes.c_int
        self._step = dll.fmi2DoStep
        self._step.argtypes = [ctypes.c_void_p, dbl, dbl, ctypes.c_int]
        self._step.restype = ctypes.c_int

    def _fail(self, what: str, status: int) -> None:
        msg = self.messages[-1] if self.messages else ""
        raise FmuRuntimeError(f"{what} failed with status {status}: {msg}")

    def compute(self, *, vx: float, vy: float, wz: float, fn: float, t: float) -> np.ndarray:
        """Friction wrench ``[fx, fy, mx, my, mz]`` (box frame, about the CoM) for these inputs."""
        buf = self._in
        buf[0] = vx
        buf[1] = vy
        buf[2] = wz
        buf[3] = fn
        c = self._c
        if c is None:
            raise FmuRuntimeError("FmuFriction is closed")
        st = self._set(c, self._in_vr, 4, buf)
        if st > 1:
            self._fail("fmi2SetReal", st)
        st = self._step(c, t, self.dt, 1)
        if st > 1:
            self._fail("fmi2DoStep", st)
        st = self._get(c, self._out_vr, 5, self._out)
        if st > 1:
            self._fail("fmi2GetReal", st)
        return self._out_np.copy()

    def close(self) -> None:
        """Terminate and free the FMU instance, unload it and delete the extracted files."""
        self._c = None
        fmu, self._fmu = self._fmu, None
        if fmu is not None:
            try:
                fmu.terminate()
            except Exception:
                pass
            try:
                fmu.freeInstance()
            except Exception:
                pass
        d, self._unzip_dir = self._unzip_dir, None
        if d is not None:
            shutil.rmtree(d, ignore_errors=True)

    def __enter__(self) -> "FmuFriction":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort
        try:
            self.close()
        except Exception:
            pass


# ---------------------------------------------------------------------------------------
# reference trajectory
# ---------------------------------------------------------------------------------------

REF_DT = 0.01
REF_T_END = 2.0
REF_FN = 196.2  # 20 kg box


def reference_trajectory() -> dict[str, np.ndarray]:
    """The documented 2 s reference input trajectory (see README), sampled every 10 ms."""
    t = np.round(np.arange(0.0, REF_T_END + REF_DT / 2, REF_DT), 12)
    return {
        "time": t,
        "vx": 0.6 * np.sin(np.pi * t),            # 0 -> 0.6 -> 0 -> ...: crosses zero (Stribeck)
        "vy": 0.2 * (t - 1.0),                    # ramp -0.2 .. 0.2
        "wz": 0.8 * np.sin(2.0 * np.pi * t + 0.3),
        "fn": np.full_like(t, REF_FN),
    }


def write_reference(out_dir: Path | None = None) -> list[Path]:
    """(Re)generate ``reference/BoxFriction_ref.csv`` and ``reference/params.json``."""
    out_dir = Path(out_dir or REFERENCE_DIR)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = FrictionParams()
    traj = reference_trajectory()
    outs = reference_friction(vx=traj["vx"], vy=traj["vy"], wz=traj["wz"], fn=traj["fn"], params=params)
    cols = ["time", *INPUT_NAMES, *OUTPUT_NAMES]
    data = np.column_stack([traj[c] for c in ["time", *INPUT_NAMES]] + list(outs))
    csv = out_dir / "BoxFriction_ref.csv"
    with open(csv, "w") as f:
        f.write(",".join(cols) + "\n")
        for row in data:
            f.write(",".join(repr(float(v)) for v in row) + "\n")
    pj = out_dir / "params.json"
    pj.write_text(json.dumps({"params": params.as_dict(), "dt": REF_DT, "t_end": REF_T_END,
                              "fn": REF_FN}, indent=2) + "\n")
    return [csv, pj]


def read_reference(ref_dir: Path | None = None) -> np.ndarray:
    """Structured array with columns time, vx, vy, wz, fn, fx, fy, mx, my, mz."""
    return np.genfromtxt(Path(ref_dir or REFERENCE_DIR) / "BoxFriction_ref.csv", delimiter=",",
                         names=True, dtype=float)


# ---------------------------------------------------------------------------------------
# benchmark
# ---------------------------------------------------------------------------------------

def _stats(ns: list[int]) -> dict[str, float]:
    us = sorted(x / 1e3 for x in ns)
    return {"median_us": statistics.median(us), "p95_us": us[min(len(us) - 1, int(0.95 * len(us)))],
            "mean_us": sum(us) / len(us)}


def bench_friction(n: int = 20000) -> dict:
    """Per-call time of ``FmuFriction.compute`` vs ``reference_friction`` (scalar call).

    Builds the FMU if needed. Returns ``{"n", "fmu": {median_us, p95_us, mean_us},
    "reference": {...}}``; the reference is timed on ``min(n, 5000)`` calls.
    """
    from .build import ensure_fmu

    params = FrictionParams()
    rng = np.random.default_rng(0)
    u = rng.uniform([-1, -1, -2, 0], [1, 1, 2, 300], size=(n, 4)).tolist()
    dt = 1e-3
    perf = time.perf_counter_ns
    res: dict = {"n": n}
    with FmuFriction(path=ensure_fmu(), params=params, dt=dt) as fr:
        for k in range(min(n, 1000)):  # warm-up
            vx, vy, wz, fn = u[k]
            fr.compute(vx=vx, vy=vy, wz=wz, fn=fn, t=k * dt)
        ts = []
        for k in range(n):
            vx, vy, wz, fn = u[k]
            t0 = perf()
            fr.compute(vx=vx, vy=vy, wz=wz, fn=fn, t=k * dt)
            ts.append(perf() - t0)
        res["fmu"] = _stats(ts)
    ts = []
    for k in range(min(n, 5000)):
        vx, vy, wz, fn = u[k]
        t0 = perf()
        reference_friction(vx=vx, vy=vy, wz=wz, fn=fn, params=params)
        ts.append(perf() - t0)
    res["reference"] = _stats(ts)
    return res


if __name__ == "__main__":  # python -m kinopush.fmu.friction -> benchmark
    print(json.dumps(bench_friction(), indent=2))
