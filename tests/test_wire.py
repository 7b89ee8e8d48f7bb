"""The run on the wire: scenario <-> Task + RunSpec, the documented start state and box, enums."""
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from kinopush.models import SCENE_XML, initial_qpos
from kinopush.node import NodeContext, ServiceError
from kinopush.plant.core import PlantCore
from kinopush.protocol import decode, load_manifest, message_types
from kinopush.runspec import scenario_from_wire, scenario_mismatch, wire_messages
from kinopush.scenario import APPROACHES, FRICTIONS, MODES, TIMINGS, ScenarioError, load_scenario
from kinopush.transport import InMemoryBus, InMemoryTransport

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
T = message_types()


def _over_the_wire(sc):
    task, spec = wire_messages(sc, session=7)
    return decode(task.encode(), expected="Task"), decode(spec.encode(), expected="RunSpec")


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_shipped_scenario_travels_the_wire_exactly(path):
    sc = load_scenario(path)
    task, spec = _over_the_wire(sc)
    back = scenario_from_wire(run=sc.run.name, spec=spec, task=task)
    assert back == sc  # every field, bit for bit
    assert scenario_mismatch(sc, back) == []
    assert task.box_present == int(sc.box.enabled)
    assert spec.n_ticks == sc.n_ticks and spec.decimation == sc.decimation


def test_walk_in_place_says_there_is_no_box():
    task, _ = _over_the_wire(load_scenario(ROOT / "scenarios" / "walk_in_place.toml"))
    assert task.box_present == 0


def test_a_file_that_differs_from_the_wire_is_named_field_by_field():
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml")
    other = sc.with_overrides(box={"mass": 12.5}, plant={"dt": 0.002}, run={"name": "x"})
    diff = scenario_mismatch(sc, other)
    assert len(diff) == 2  # the run id is not compared
    assert any(d.startswith("box.mass: file 10.0, wire 12.5") for d in diff)
    assert any(d.startswith("plant.dt:") for d in diff)


def _served(sc, *, spec_edit=None):
    bus = InMemoryBus()
    sup = InMemoryTransport(bus)
    task, spec = _over_the_wire(sc)
    if spec_edit:
        spec_edit(spec)
    sup.serve_latched(f"kinopush/{sc.run.name}/supervisor/task", lambda: task.encode())
    sup.serve_latched(f"kinopush/{sc.run.name}/supervisor/run", lambda: spec.encode())
    return NodeContext(service="mapper", run=sc.run.name, transport=InMemoryTransport(bus))


def test_a_service_builds_its_scenario_from_the_wire_and_checks_a_file():
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml")
    got, spec, task = _served(sc).join_run()
    assert got == sc and spec.session == 7 and task.mode == MODES.index("push")
    with pytest.raises(ServiceError) as ei:
        _served(sc).join_run(expect=sc.with_overrides(box={"mu_ground": 0.3}))
    assert ei.value.service == "mapper"
    assert "box.mu_ground: file 0.3, wire 0.5" in str(ei.value)


@pytest.mark.parametrize("edit,needle", [
    (lambda s: setattr(s, "n_ticks", 5), "RunSpec.n_ticks"),
    (lambda s: setattr(s, "timing", 9), "RunSpec.timing"),
    (lambda s: setattr(s, "dt", 1.0), "plant.dt"),
    (lambda s: setattr(s, "disturbances", "[[1, 2]]"), "RunSpec.disturbances"),
])
def test_an_invalid_run_description_blames_the_supervisor_and_names_the_field(edit, needle):
    sc = load_scenario(ROOT / "scenarios" / "stand.toml")
    with pytest.raises(ServiceError) as ei:
        _served(sc, spec_edit=edit).join_run()
    assert ei.value.service == "supervisor" and needle in str(ei.value)


def test_manifest_enums_are_the_scenario_choices():
    assert T["Task"].enums["mode"] == MODES
    assert T["Task"].enums["approach"] == APPROACHES
    assert T["RunSpec"].enums["timing"] == TIMINGS
    assert T["RunSpec"].enums["friction"] == FRICTIONS
    msg = T["ServiceStatus"].make(service="plant", state=3)
    assert T["ServiceStatus"].to_dict(msg, enum_names=True)["state"] == "done"
    assert T["Task"].enum_name("mode", 9) == "?9"
    with pytest.raises(ValueError):
        T["Task"].enum_value("mode", "fly")


# -- the documented start state (protocol/README.md, "The initial state") ---------------------
HOME_TRUNK_Z = 0.5485                                # hector.xml keyframe "home"
TOUCH_TRUNK_Z = 0.1265 + 0.0705 + 0.04 + 0.44 * math.cos(math.radians(45))  # soles on z = 0
DROP = 0.373016e-3                                   # m, the documented difference


def test_the_initial_state_is_the_documented_one():
    q = initial_qpos()
    assert q[2] == pytest.approx(TOUCH_TRUNK_Z, abs=1e-12)
    assert HOME_TRUNK_Z - q[2] == pytest.approx(DROP, abs=1e-9)
    assert np.array_equal(q[3:7], [1, 0, 0, 0])
    deg = np.degrees(q[7:])
    leg = [0, 0, 45, -90, 45]
    np.testing.assert_allclose(deg, leg + leg + [-20, 5, -90, -20, -5, -90], atol=1e-12)
    # the plant starts exactly there (from the wire), with the lowest sole point on the floor
    sc = load_scenario(ROOT / "scenarios" / "stand.toml")
    _task, spec = _over_the_wire(sc)
    wire_q = np.concatenate((spec.p_WB0, spec.quat_WB0_wxyz, spec.q0))
    plant = PlantCore(scenario=sc, initial_qpos=wire_q)
    st = plant.reset().state
    assert np.array_equal(np.concatenate((st.p_WB, st.quat_WB_wxyz, st.q)), q)
    m, d = plant.model, plant.data
    soles = [d.site_xpos[m.site(f"{s}_{p}").id][2] for s in ("left", "right") for p in ("toe", "heel")]
    assert min(soles) == pytest.approx(0.0, abs=1e-15)
    assert not np.any(st.v_WB_W) and not np.any(st.qd)


# -- the documented box (protocol/README.md, "The box") ----------------------------------------
def _documented_box_xml(*, l, w, h, mass, x, y, yaw, mu_ground, mu_hand, fmu):
    """The box exactly as protocol/README.md describes it, written as MJCF by hand."""
    l, w, h, mass, x, y, yaw, mu_ground, mu_hand = map(float, (l, w, h, mass, x, y, yaw, mu_ground, mu_hand))
    pair = ('condim="1" friction="1e-5 1e-5 1e-5 1e-5 1e-5"' if fmu else
            f'condim="3" friction="{mu_ground!r} {mu_ground!r} 0 0 0"')
    return f"""
  <worldbody>
    <body name="box" pos="{x!r} {y!r} {h / 2!r}" quat="{math.cos(yaw / 2)!r} 0 0 {math.sin(yaw / 2)!r}">
      <freejoint name="box_free"/>
      <geom name="box" type="box" size="{l / 2!r} {w / 2!r} {h / 2!r}" mass="{mass!r}"
            friction="{mu_hand!r} 0.005 0.0001" contype="1" conaffinity="5"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="world" body2="box"/>
    <pair geom1="floor" geom2="box" {pair}/>
  </contact>
"""


@pytest.mark.parametrize("name,fmu", [("push_10kg", False), ("push_turn", False), ("push_10kg", True)])
def test_a_box_built_from_the_documented_numbers_alone_is_the_plants(name, fmu):
    sc = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    if fmu:
        sc = sc.with_overrides(plant={"friction": "fmu"})
    task, _ = _over_the_wire(sc)
    l, w, h = task.box_size_m
    box = _documented_box_xml(l=l, w=w, h=h, mass=task.box_mass_kg, x=task.p_box0_W[0],
                              y=task.p_box0_W[1], yaw=task.yaw_box0, mu_ground=task.mu_ground,
                              mu_hand=task.mu_hand, fmu=fmu)
    xml = SCENE_XML.read_text().replace("</mujoco>", box + "</mujoco>")
    mine = mujoco.MjModel.from_xml_string(xml, {"hector.xml": (SCENE_XML.parent / "hector.xml").read_bytes()})
    mine.opt.timestep = sc.plant.dt / sc.plant.substeps
    mine.geom_friction[mine.geom("floor").id, 0] = task.mu_foot  # documented: floor = mu_foot
    plant = PlantCore(scenario=sc, friction_model=object() if fmu else None)
    theirs = plant.model
    for attr in ("body_mass", "body_inertia", "body_pos", "body_quat", "geom_size", "geom_friction",
                 "geom_contype", "geom_conaffinity", "geom_condim", "geom_solref", "geom_solimp",
                 "pair_dim", "pair_friction", "pair_solref", "pair_solimp", "pair_margin", "pair_gap",
                 "exclude_signature", "qpos0"):
        np.testing.assert_array_equal(getattr(mine, attr), getattr(theirs, attr), err_msg=attr)
    if fmu:
        return
    # and it moves the same: 0.3 s of a 60 N shove on the box, the robot limp (zero torques)
    runs = []
    for m in (mine, theirs):
        d = mujoco.MjData(m)
        d.qpos[:] = theirs.qpos0
        d.qpos[:23] = initial_qpos()
        for k in range(300):
            d.xfrc_applied[m.body("box").id, :3] = [60.0 * math.cos(task.yaw_box0),
                                                    60.0 * math.sin(task.yaw_box0), 0.0]
            mujoco.mj_step(m, d)
        runs.append(d.qpos.copy())
    assert np.array_equal(runs[0], runs[1])
    assert np.linalg.norm(runs[0][23:25] - theirs.qpos0[23:25]) > 1e-3  # it did slide


def test_echo_of_a_message_prints_enum_names():
    from kinopush.cli import _show

    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml")
    task, spec = wire_messages(sc, session=1)
    text = _show("kinopush/x/supervisor/task", task.encode(), as_json=False, latched=True)
    assert "(Task, latched)" in text and "mode: push" in text and "approach: loco_manip+pose" in text
    js = _show("kinopush/x/supervisor/run", spec.encode(), as_json=True)
    assert '"timing": "lockstep"' in js and '"friction": "mujoco"' in js


def test_runspec_key_is_in_the_manifest():
    man = load_manifest()
    spec = man.key("supervisor", "run")
    assert spec.type == "RunSpec" and spec.latched and spec.publisher == "supervisor"


def test_scenarios_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_scenario("push_10kg").run.name == "push_10kg"
    assert load_scenario("stand.toml").box.enabled
    with pytest.raises(ScenarioError) as ei:
        load_scenario("no_such_scenario")
    assert "push_10kg" in str(ei.value) and "not found" in str(ei.value)
