"""Scenario files (TOML): typed, validated, reject unknown keys.

Every error is a :class:`ScenarioError` naming the field (dotted path), the value and the
allowed range; the CLI turns it into exit code 2 before any process starts.
"""
from __future__ import annotations

import dataclasses
import math
import re
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MODES = ("stand", "walk_in_place", "walk", "push")
APPROACHES = ("loco_manip+pose", "loco_manip", "locomotion+pose", "locomotion")
TIMINGS = ("lockstep", "realtime")
#: co-simulation coupling of the plant and the mapper (protocol/README.md, "Coupling")
COUPLINGS = ("gauss-seidel", "jacobi")
#: what the mapper sends (protocol/README.md, JointCommand): pure joint torques, or the motor
#: command (q, qd, kp, kd, tau) with joint-space gains for the swing legs and the hands
MAPPER_COMMANDS = ("torque", "motor_pd")
FRICTIONS = ("mujoco", "fmu")


class ScenarioError(ValueError):
    """Invalid scenario input. Attributes: field (dotted path), value, allowed."""

    def __init__(self, field: str, value: Any, allowed: str):
        super().__init__(f"scenario field '{field}' = {value!r}: allowed {allowed}")
        self.field = field
        self.value = value
        self.allowed = allowed


#: run ids (the Zenoh key chunk after ``kinopush/`` and the run directory's name): letters,
#: digits, '_' and '-' (no '/', '*', '$', '.', '?', '#', spaces)
RUN_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
RUN_ID_ALLOWED = "1-64 letters, digits, '_' or '-' (one key chunk: no '/', '*', '$', '.' or spaces)"


def run_id_problem(run_id) -> str | None:
    """What is wrong with ``run_id`` (the allowed form), or None if it is a valid run id."""
    return None if isinstance(run_id, str) and RUN_ID_RE.match(run_id) else RUN_ID_ALLOWED


def _f(default, *, lo=None, hi=None, lo_open=False, choices=None, length=None, doc="",
       pattern=None):
    return field(default=default, metadata=dict(lo=lo, hi=hi, lo_open=lo_open, choices=choices,
                                                 length=length, doc=doc, pattern=pattern))


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    name: str = _f("run", doc="run id used in the Zenoh keys", pattern=RUN_ID_RE)
    duration: float = _f(10.0, lo=0.0, hi=3600.0, lo_open=True, doc="simulated time, s")
    timing: str = _f("lockstep", choices=TIMINGS)
    coupling: str = _f("gauss-seidel", choices=COUPLINGS,
                       doc="gauss-seidel: the plant steps tick k with the command computed from "
                           "state k; jacobi: with the one computed from state k-1 (one tick of "
                           "delay; the plant and the mapper compute in parallel)")
    seed: int = _f(0, lo=0, hi=2**31 - 1)
    timeout: float = _f(2.0, lo=0.05, hi=60.0, doc="lockstep: max wait for a service, s")
    startup_timeout: float = _f(60.0, lo=1.0, hi=600.0, doc="max wait for services to join, s")


@dataclass(frozen=True, kw_only=True)
class BoxConfig:
    size: tuple = _f((0.5, 0.5, 0.5), lo=0.05, hi=3.0, length=3, doc="l, w, h, m")
    mass: float = _f(10.0, lo=0.0, hi=200.0, lo_open=True, doc="kg")
    mu_ground: float = _f(0.5, lo=0.0, hi=2.0, lo_open=True)
    mu_hand: float = _f(0.8, lo=0.0, hi=2.0, lo_open=True)
    position: tuple = _f((0.8, 0.0), lo=-50.0, hi=50.0, length=2, doc="centre x, y in W, m")
    yaw: float = _f(0.0, lo=-math.pi, hi=math.pi, doc="rad")
    enabled: bool = _f(True)


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    mu_foot: float = _f(1.0, lo=0.0, hi=2.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class CommandConfig:
    mode: str = _f("stand", choices=MODES)
    approach: str = _f("loco_manip+pose", choices=APPROACHES)
    velocity: tuple = _f((0.0, 0.0, 0.0), lo=-2.0, hi=2.0, length=3,
                         doc="forward m/s, lateral m/s, yaw rate rad/s (trunk frame)")
    start_time: float = _f(0.5, lo=0.0, hi=3600.0)
    yaw_waypoints: tuple = _f((), doc="list of [t_s, yaw_rad]")
    path_waypoints: tuple = _f((), doc="list of [t_s, x_m, y_m] in W: the CoM (walk) or box centre "
                                       "(push) reference, linear in time")


@dataclass(frozen=True, kw_only=True)
class Disturbance:
    force: tuple = _f((0.0, 0.0, 0.0), lo=-2000.0, hi=2000.0, length=3, doc="N, world frame, on the box CoM")
    start: float = _f(0.0, lo=0.0, hi=3600.0, doc="s")
    duration: float = _f(0.1, lo=0.0, hi=3600.0, lo_open=True, doc="s")


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    dt: float = _f(0.001, lo=1e-4, hi=0.005, doc="control tick, s")
    substeps: int = _f(1, lo=1, hi=20, doc="physics steps per tick")
    friction: str = _f("mujoco", choices=FRICTIONS)
    fmu: str = _f("", doc="path of a friction FMU ('' = the project's built-in BoxFriction FMU)")
    mu_static: float = _f(0.0, lo=0.0, hi=2.0, doc="FMU static coefficient; 0 = 1.2 x mu_ground")
    v_stribeck: float = _f(0.05, lo=0.0, hi=10.0, lo_open=True, doc="FMU Stribeck velocity, m/s")
    c_viscous: float = _f(0.0, lo=0.0, hi=1000.0, doc="FMU viscous coefficient, N s/m")


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    rate_hz: float = _f(25.0, lo=1.0, hi=500.0)
    horizon: int = _f(10, lo=1, hi=50)
    latency: float = _f(0.0, lo=0.0, hi=0.2,
                        doc="s, modelled compute time of an MPC update: in lockstep the mapper "
                            "uses a wrench from the first tick at or after its state's time + "
                            "latency, as a robot uses its MPC's answer when it is computed (in "
                            "real time: when it comes)")


@dataclass(frozen=True, kw_only=True)
class MapperConfig:
    command: str = _f("torque", choices=MAPPER_COMMANDS,
                      doc="torque: kp = kd = 0 everywhere; motor_pd: the swing legs and hands get "
                          "joint targets and gains that the plant's motor PD tracks between commands")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    run: RunConfig = field(default_factory=RunConfig)
    box: BoxConfig = field(default_factory=BoxConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    command: CommandConfig = field(default_factory=CommandConfig)
    disturbance: tuple = field(default=())  # tuple[Disturbance, ...]
    plant: PlantConfig = field(default_factory=PlantConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    source: str = field(default="", compare=False)

    @property
    def decimation(self) -> int:
        """Plant ticks per controller update."""
        return max(1, int(round(1.0 / (self.controller.rate_hz * self.plant.dt))))

    @property
    def wrench_latency(self) -> int:
        """L: plant ticks from a wrench's state to the first state the mapper answers with it,
        ceil(controller.latency / plant.dt) (protocol/README.md, "Coupling")."""
        return int(math.ceil(self.controller.latency / self.plant.dt - 1e-9))

    @property
    def n_ticks(self) -> int:
        return int(round(self.run.duration / self.plant.dt))

    def with_overrides(self, **sections) -> "Scenario":
        """Copy with fields replaced, e.g. ``with_overrides(run={"duration": 2.0})``."""
        d = to_dict(self)
        for sec, vals in sections.items():
            if isinstance(vals, dict):
                d.setdefault(sec, {}).update(vals)
            else:
                d[sec] = vals
        return from_dict(d, source=self.source)


_SECTIONS = {"run": RunConfig, "box": BoxConfig, "robot": RobotConfig, "command": CommandConfig,
             "plant": PlantConfig, "controller": ControllerConfig, "mapper": MapperConfig}


def _check_number(path: str, v: Any, md: dict, want_int: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(path, v, f"a number{_range_text(md)}")
    if want_int and not isinstance(v, int):
        raise ScenarioError(path, v, f"an integer{_range_text(md)}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(path, v, f"a finite number{_range_text(md)}")
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (v < lo or (md.get("lo_open") and v <= lo)):
        raise ScenarioError(path, v, _range_text(md).strip(" ,") or "in range")
    if hi is not None and v > hi:
        raise ScenarioError(path, v, _range_text(md).strip(" ,") or "in range")
    return v


def _range_text(md: dict) -> str:
    lo, hi = md.get("lo"), md.get("hi")
    if lo is None and hi is None:
        return ""
    left = "(" if md.get("lo_open") else "["
    return f" in {left}{lo}, {hi}]"


#: waypoint fields: (numbers per waypoint, what the error message asks for)
_WAYPOINTS = {"yaw_waypoints": (2, "[t_s, yaw_rad] pairs"),
              "path_waypoints": (3, "[t_s, x_m, y_m] triples")}


def _build(cls, data: Any, path: str):
    if not isinstance(data, dict):
        raise ScenarioError(path, data, "a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in known:
            raise ScenarioError(f"{path}.{k}", data[k], f"one of the keys {sorted(known)} (unknown key)")
    kwargs = {}
    for name, f in known.items():
        if name not in data:
            continue
        v, md, p = data[name], f.metadata, f"{path}.{name}"
        default = f.default
        if md.get("choices"):
            if v not in md["choices"]:
                raise ScenarioError(p, v, f"one of {list(md['choices'])}")
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise ScenarioError(p, v, "true or false")
        elif isinstance(default, str):
            if not isinstance(v, str):
                raise ScenarioError(p, v, "a string")
            if md.get("pattern") is not None and not md["pattern"].match(v):
                raise ScenarioError(p, v, RUN_ID_ALLOWED)
        elif name in _WAYPOINTS:
            n, what = _WAYPOINTS[name]
            if not isinstance(v, list) or not all(
                    isinstance(w, list) and len(w) == n and all(
                        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                        for x in w) for w in v):
                raise ScenarioError(p, v, f"a list of {what}")
            v = tuple(tuple(float(x) for x in w) for w in v)
            ts = [w[0] for w in v]
            if name == "path_waypoints":
                # strictly: a zero-length segment would be a jump of the position reference
                if any(t < 0 for t in ts) or any(b <= a for a, b in zip(ts, ts[1:])):
                    raise ScenarioError(p, v, "waypoint times >= 0 and strictly increasing")
            elif ts != sorted(ts) or any(t < 0 for t in ts):
                raise ScenarioError(p, v, "waypoint times >= 0 and increasing")
        elif isinstance(default, tuple):
            n = md.get("length")
            if not isinstance(v, list) or len(v) != n:
                raise ScenarioError(p, v, f"a list of {n} numbers{_range_text(md)}")
            v = tuple(float(_check_number(f"{p}[{i}]", x, md, False)) for i, x in enumerate(v))
        elif isinstance(default, int):
            v = int(_check_number(p, v, md, True))
        else:
            v = float(_check_number(p, v, md, False))
        kwargs[name] = v
    return cls(**kwargs)


def from_dict(data: dict, *, source: str = "") -> Scenario:
    if not isinstance(data, dict):
        raise ScenarioError("<root>", data, "a TOML table")
    allowed = set(_SECTIONS) | {"disturbance"}
    for k in data:
        if k not in allowed:
            raise ScenarioError(k, data[k], f"one of the sections {sorted(allowed)} (unknown key)")
    kwargs = {sec: _build(cls, data[sec], sec) for sec, cls in _SECTIONS.items() if sec in data}
    dist = data.get("disturbance", [])
    if not isinstance(dist, list):
        raise ScenarioError("disturbance", dist, "an array of tables [[disturbance]]")
    kwargs["disturbance"] = tuple(_build(Disturbance, d, f"disturbance[{i}]") for i, d in enumerate(dist))
    sc = Scenario(**kwargs, source=source)
    _cross_checks(sc)
    return sc


#: m, the box footprint's least distance from the origin (the trunk at the start): the robot's
#: feet and hands stand within about 0.2 m of it
ROBOT_CLEARANCE = 0.2


def _box_clearance(box) -> float:
    """Distance (m) from the origin to the box's footprint (rectangle l x w at ``position``,
    rotated by ``yaw``); 0 if the origin is inside it."""
    l, w = box.size[0], box.size[1]
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    x, y = -box.position[0], -box.position[1]
    # the origin in the box frame
    xb, yb = c * x + s * y, -s * x + c * y
    return math.hypot(max(abs(xb) - l / 2, 0.0), max(abs(yb) - w / 2, 0.0))


def _cross_checks(sc: Scenario) -> None:
    if sc.box.enabled and _box_clearance(sc.box) < ROBOT_CLEARANCE:
        raise ScenarioError("box.position", list(sc.box.position),
                            f"a box footprint at least {ROBOT_CLEARANCE} m from the robot's start (the origin)")
    if sc.plant.friction == "fmu" and sc.plant.mu_static and sc.plant.mu_static < sc.box.mu_ground:
        raise ScenarioError("plant.mu_static", sc.plant.mu_static,
                            f">= box.mu_ground ({sc.box.mu_ground}) or 0 for the default")
    cmd = sc.command
    if cmd.path_waypoints:
        if cmd.mode not in ("walk", "push"):
            raise ScenarioError("command.path_waypoints", [list(w) for w in cmd.path_waypoints],
                                f"empty unless command.mode is walk or push (it is {cmd.mode})")
        if cmd.velocity[0] != 0 or cmd.velocity[1] != 0:
            raise ScenarioError("command.velocity", list(cmd.velocity),
                                "[0, 0, yaw_rate] with command.path_waypoints (the path sets the velocity)")
    for i, d in enumerate(sc.disturbance):
        if d.start >= sc.run.duration:
            raise ScenarioError(f"disturbance[{i}].start", d.start, f"< run.duration ({sc.run.duration})")
    if sc.controller.rate_hz * sc.plant.dt > 1.0 + 1e-9:  # the controller cannot outrun the plant tick
        raise ScenarioError("controller.rate_hz", sc.controller.rate_hz, f"<= 1/plant.dt ({1 / sc.plant.dt:g} Hz)")


def with_comm_step(sc: Scenario, step_s: float) -> Scenario:
    """``sc`` with a communication step (the plant tick, s) of ``step_s`` over the same physics step
    (``plant.dt / plant.substeps``), as an FMI master's communication step: the mapper's command
    holds for the tick and the plant's motor PD (``mapper.command = "motor_pd"``) is evaluated at
    every physics step. Raises :class:`ScenarioError` (field ``plant.dt``) unless ``step_s`` is a
    whole multiple of the physics step, within plant.dt's range, and divides the controller period."""
    phys = sc.plant.dt / sc.plant.substeps
    n = round(float(step_s) / phys)
    if n < 1 or abs(n * phys - float(step_s)) > 1e-9 * max(1.0, n):
        raise ScenarioError("plant.dt", step_s, f"a whole multiple of the physics step ({phys * 1e3:g} ms)")
    period = 1.0 / sc.controller.rate_hz
    ticks = period / (n * phys)
    if abs(ticks - round(ticks)) > 1e-6:
        raise ScenarioError("plant.dt", step_s, f"a divisor of the controller period ({period * 1e3:g} ms)")
    return sc.with_overrides(plant={"dt": n * phys, "substeps": n})


def comm_steps(*, physics_step_s: float, controller_rate_hz: float) -> list[float]:
    """Every communication step (s) :func:`with_comm_step` accepts over this physics step and
    controller rate: whole multiples of the physics step, within plant.dt's range, that divide
    the controller period; ascending."""
    hi = next(f.metadata["hi"] for f in dataclasses.fields(PlantConfig) if f.name == "dt")
    period = 1.0 / controller_rate_hz
    out = []
    for n in range(1, int(hi / physics_step_s + 1e-9) + 1):
        ticks = period / (n * physics_step_s)
        if abs(ticks - round(ticks)) <= 1e-6:
            out.append(n * physics_step_s)
    return out


def add_command_options(ap) -> None:
    """``--mapper-command`` and ``--comm-step`` on a CLI's argparse parser: what the mapper sends
    and how often (a real-time run on a machine too slow for the paper's 1 kHz keeps up with a
    longer step); :func:`command_options` applies them."""
    ap.add_argument("--mapper-command", choices=MAPPER_COMMANDS, help="override mapper.command")
    ap.add_argument("--comm-step", type=float, metavar="S",
                    help="communication step (plant tick, s), a whole multiple of the physics step "
                         "that divides the controller period: the command holds for the tick and the "
                         "motor PD runs at every physics step (default: the scenario's plant.dt, 1 ms)")


def command_options(sc: Scenario, args, *, prog: str) -> Scenario:
    """``sc`` with the ``--mapper-command`` and ``--comm-step`` of :func:`add_command_options`
    (absent or None: unchanged); a bad step exits 2 naming ``plant.dt`` and its allowed values."""
    command, step_s = getattr(args, "mapper_command", None), getattr(args, "comm_step", None)
    if command:
        sc = sc.with_overrides(mapper={"command": command})
    if step_s is None:
        return sc
    try:
        return with_comm_step(sc, step_s)
    except ScenarioError as e:
        print(f"{prog}: --comm-step: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def latency_option(sc: Scenario, latency_s: float | None, *, prog: str) -> Scenario:
    """``sc`` with ``controller.latency`` = ``latency_s`` for a CLI's ``--controller-latency``
    (None: ``sc`` unchanged); a bad value prints the field, the value and the allowed range and
    exits 2."""
    if latency_s is None:
        return sc
    try:
        return sc.with_overrides(controller={"latency": latency_s})
    except ScenarioError as e:
        print(f"{prog}: --controller-latency: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def shipped_scenarios() -> list[str]:
    """Names of the scenarios that ship with the package (``kinopush run NAME``)."""
    from kinopush import SHARE_DIR

    return sorted(p.stem for p in (SHARE_DIR / "scenarios").glob("*.toml"))


def find_scenario(path: str | Path) -> Path:
    """A scenario file: ``path`` if it exists, else the shipped scenario of that name
    (``push_10kg`` or ``push_10kg.toml``, from any directory)."""
    from kinopush import SHARE_DIR

    p = Path(path)
    if p.is_file():
        return p
    if p.name == str(path):  # a bare name, not a path
        shipped = SHARE_DIR / "scenarios" / (p.name if p.suffix == ".toml" else p.name + ".toml")
        if shipped.is_file():
            return shipped
    raise ScenarioError("<file>", str(p), "an existing scenario file or the name of a shipped "
                        f"scenario ({', '.join(shipped_scenarios())}); not found")


def load_scenario(path: str | Path) -> Scenario:
    p = find_scenario(path)
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<file>", str(p), f"valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ScenarioError("<file>", str(p), "a UTF-8 text file") from None
    sc = from_dict(data, source=str(p.resolve()))
    if sc.run.name == "run":  # the file's name, made a valid run id
        name = re.sub(r"[^A-Za-z0-9_-]", "_", p.stem)[:64] or "run"
        sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, name=name))
    return sc


def to_dict(sc: Scenario) -> dict:
    d = {}
    for sec in _SECTIONS:
        obj = getattr(sc, sec)
        d[sec] = {f.name: (list(map(list, v)) if f.name in _WAYPOINTS else list(v) if isinstance(v, tuple) else v)
                  for f in dataclasses.fields(obj) for v in [getattr(obj, f.name)]}
    d["disturbance"] = [{f.name: (list(getattr(x, f.name)) if isinstance(getattr(x, f.name), tuple)
                                  else getattr(x, f.name)) for f in dataclasses.fields(x)}
                        for x in sc.disturbance]
    return d


def to_toml(sc: Scenario) -> str:
    """Serialise (for the run directory) without a TOML-writer dependency."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    d = to_dict(sc)
    lines = []
    for sec in _SECTIONS:
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in d[sec].items()]
        lines.append("")
    for dist in d["disturbance"]:
        lines.append("[[disturbance]]")
        lines += [f"{k} = {val(v)}" for k, v in dist.items()]
        lines.append("")
    return "\n".join(lines)
