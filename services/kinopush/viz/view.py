"""3D view of a run in Rerun: ``kinopush view --run ID [--connect EP]`` (live, from the keys) or
``kinopush view RUN_DIR`` (a recording, the same way). ``--save out.rrd`` writes a Rerun file.

The view serves Rerun's web viewer from the installed package (no network needed): open the
printed address in a browser. Both modes feed the same :class:`RerunLogger` with decoded
messages, in order:

- ``world/robot/<body>``: the robot from its MJCF geometry (static shapes per body, one pose per
  body at the live joint state, 50 Hz), ``world/box``, ``world/floor``;
- ``world/forces/measured`` (red, PlantDiag contact forces) and ``world/forces/commanded`` (blue,
  MpcWrench) arrows at the hands and feet (hands: the force BY the hand ON the box, ending at the
  hand; feet: ground reaction);
- ``world/mpc/com_path``, ``com_ref``, ``box_path``, ``box_ref`` (lines) and ``footholds``
  (points) from ControllerPreview;
- time plots under ``plots/``: box position and velocity against the MPC's reference, trunk
  height, roll and pitch, hand and foot forces (MPC against plant), torque / limit per joint group.

The live view is an independent process, a Zenoh client of the run's router (``kinopush run
--listen EP`` fixes the router's endpoint). It only subscribes: it cannot slow a lockstep run,
and it skips nothing it receives but what it decimates: poses, plots and arrows at 50 Hz.
"""
from __future__ import annotations

import argparse
import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("kinopush.view")

APP_ID = "kinopush"
TIMELINE = "sim_time"
#: ticks between robot poses, state plots and PlantDiag arrows/plots (50 Hz at 1 kHz: a browser
#: viewer on a CPU keeps up with a live run; the recording keeps every message)
POSE_EVERY = 20
PLOT_EVERY = 20
#: plot series colours by the last path element (plant / measured light, MPC dark)
SERIES_RGBA = {
    "x": (31, 119, 180), "y": (150, 150, 150), "x_ref": (44, 160, 44), "v_x": (31, 119, 180),
    "v_x_ref": (44, 160, 44), "z": (31, 119, 180), "roll": (214, 39, 40), "pitch": (31, 119, 180),
    "left_x_plant": (120, 190, 240), "left_x_mpc": (20, 70, 160), "right_x_plant": (255, 180, 110),
    "right_x_mpc": (200, 90, 0), "left_z_plant": (150, 220, 150), "left_z_mpc": (20, 120, 20),
    "right_z_plant": (240, 160, 220), "right_z_mpc": (150, 30, 130), "left_leg": (31, 119, 180),
    "right_leg": (255, 127, 14), "left_arm": (44, 160, 44), "right_arm": (214, 39, 40)}
#: entity paths the view logs (the browser test checks them)
ENTITIES = ("world/robot/trunk", "world/box", "world/forces/measured",
            "world/forces/commanded", "world/mpc/com_path", "world/mpc/com_ref", "world/mpc/footholds",
            "plots/box_position/x", "plots/box_velocity/v_x", "plots/trunk_height/z",
            "plots/trunk_angles/roll", "plots/hand_forces/left_x_mpc", "plots/foot_forces/left_z_plant",
            "plots/torque_ratio/left_leg")


def _rgba255(rgba) -> list[int]:
    return [int(round(255 * float(c))) for c in rgba]


def _xyzw(q_wxyz) -> list[float]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return [x, y, z, w]


def blueprint():
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(origin=f"plots/{n}", name=t) for n, t in (
        ("box_position", "box x vs reference, m"), ("box_velocity", "box v_x vs reference, m/s"),
        ("trunk_height", "trunk height, m"), ("trunk_angles", "trunk roll / pitch, deg"),
        ("hand_forces", "hand forces MPC vs plant, N"), ("foot_forces", "foot F_z MPC vs plant, N"),
        ("torque_ratio", "|tau| / limit per joint group"))]
    # an orbit camera behind and left of the robot that follows the trunk; the grid is the floor
    eye = rrb.EyeControls3D(kind=rrb.components.Eye3DKind.Orbital, position=[-0.9, -1.6, 1.1],
                            look_target=[0.45, 0.0, 0.35], tracking_entity="world/robot/trunk")
    view3d = rrb.Spatial3DView(origin="world", name="robot and box", eye_controls=eye,
                               line_grid=rrb.LineGrid3D(visible=True, spacing=0.25),
                               background=[235, 238, 242])
    return rrb.Blueprint(
        rrb.Horizontal(view3d, rrb.Grid(*plots), column_shares=[3, 2]),
        rrb.TimePanel(state="collapsed"), collapse_panels=True)


class RerunLogger:
    """Logs decoded kinopush messages (any order of types, ticks increasing) to a Rerun recording.

    ``dt``: plant step, s (read from the first PlantState with tick > 0 when None). The scene is
    built from the Task (live) or given (replay); without it nothing 3-D is logged.
    """

    def __init__(self, rec, *, dt: float | None = None, scene=None):
        self.rec = rec
        self.dt = dt
        self.scene = scene
        self.has_box = None
        self._static_done = False
        self._last_state = None
        self._p_box0 = None
        self.counts: dict[str, int] = {}
        self._styled: set[str] = set()

    # -- dispatch -----------------------------------------------------------------------
    def handle(self, msg) -> None:
        name = msg.TYPE.name
        self.counts[name] = self.counts.get(name, 0) + 1
        fn = getattr(self, f"_on_{name}", None)
        if fn is not None:
            fn(msg)

    def _time(self, tick: int) -> None:
        self.rec.set_time(TIMELINE, duration=tick * (self.dt or 1e-3))

    def _log(self, path: str, obj, *, static: bool = False) -> None:
        self.rec.log(path, obj, static=static)

    # -- static scene -------------------------------------------------------------------
    def _on_Task(self, task) -> None:
        if self.scene is None:
            from kinopush.viz.scene import Scene, box_of_task

            self.scene = Scene(box=box_of_task(task))

    def _log_static(self) -> None:
        import rerun as rr

        fill = rr.components.FillMode.Solid
        for s in self.scene.shapes:
            if s.body == "box" and not self.has_box:
                continue
            path = f"{self._body_path(s.body)}/{s.name}"
            col = [_rgba255(s.rgba)]
            q = rr.Quaternion(xyzw=_xyzw(s.quat_wxyz))
            pos = np.array(s.pos)
            if s.kind == "box":
                obj = rr.Boxes3D(half_sizes=[s.size], centers=[pos], quaternions=[q], colors=col, fill_mode=fill)
            elif s.kind == "sphere":
                obj = rr.Ellipsoids3D(half_sizes=[[s.size[0]] * 3], centers=[pos], colors=col, fill_mode=fill)
            elif s.kind == "cylinder":
                obj = rr.Cylinders3D(lengths=[2 * s.size[1]], radii=[s.size[0]], centers=[pos], quaternions=[q],
                                     colors=col, fill_mode=fill)
            else:  # capsule: Rerun's starts at its origin and runs along +z
                axis = _rot_wxyz(s.quat_wxyz)[:, 2]
                obj = rr.Capsules3D(lengths=[2 * s.size[1]], radii=[s.size[0]],
                                    translations=[pos - axis * s.size[1]], quaternions=[q], colors=col,
                                    fill_mode=fill)
            self._log(path, obj, static=True)
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._static_done = True

    @staticmethod
    def _body_path(body: str) -> str:
        return "world/box" if body == "box" else f"world/robot/{body}"

    # -- per message ----------------------------------------------------------------------
    def _on_PlantState(self, st) -> None:
        import rerun as rr

        if self.dt is None and st.tick > 0:
            self.dt = float(st.t) / st.tick
        if self.has_box is None:
            self.has_box = float(np.linalg.norm(st.quat_WO_wxyz)) > 0.5   # no box: zeros on the wire
            self._p_box0 = np.array(st.p_WO, float)
        if st.tick % PLOT_EVERY and self._last_state is not None:
            return
        self._last_state = st
        self._time(st.tick)
        if self.scene is not None:
            if not self._static_done:
                self._log_static()
            self.scene.set_state(st)
            if st.tick % POSE_EVERY == 0:
                for b in self.scene.bodies:
                    if b == "box" and not self.has_box:
                        continue
                    p, q = self.scene.body_pose(b)
                    self._log(self._body_path(b), rr.Transform3D(translation=p, quaternion=rr.Quaternion(xyzw=_xyzw(q))))
        from kinopush.models import TAU_MAX
        from kinopush.robot import R_from_quat_wxyz, rpy_from_R
        from kinopush.viz.plots import JOINT_GROUPS

        rpy = np.degrees(rpy_from_R(R_from_quat_wxyz(st.quat_WB_wxyz)))
        self._scalar("plots/trunk_height/z", st.p_WB[2])
        self._scalar("plots/trunk_angles/roll", rpy[0])
        self._scalar("plots/trunk_angles/pitch", rpy[1])
        if self.has_box:
            self._scalar("plots/box_position/x", st.p_WO[0])
            self._scalar("plots/box_position/y", st.p_WO[1])
            self._scalar("plots/box_velocity/v_x", st.v_WO_W[0])
        ratio = np.abs(np.asarray(st.tau_applied)) / TAU_MAX
        for name, sl in JOINT_GROUPS:
            self._scalar(f"plots/torque_ratio/{name.replace(' ', '_')}", float(ratio[sl].max()))

    def _scalar(self, path: str, v) -> None:
        import rerun as rr

        if path not in self._styled:
            self._styled.add(path)
            name = path.rsplit("/", 1)[-1]
            col = SERIES_RGBA.get(name)
            self._log(path, rr.SeriesLines(names=[name], colors=[col] if col else None, widths=[1.5]),
                      static=True)
        self._log(path, rr.Scalars([float(v)]))

    def _arrows(self, path: str, msg, fh: str, ff: str, rgba) -> None:
        import rerun as rr

        from kinopush.viz.scene import force_arrows

        if self.scene is None or self._last_state is None:
            return
        kw = {"diag": msg} if fh == "f_hand_box_W" else {"wrench": msg}
        arrows = force_arrows(self.scene, **kw)
        self._log(path, rr.Arrows3D(origins=[a[0] for a in arrows], vectors=[a[1] for a in arrows],
                                    colors=[_rgba255(rgba)] * len(arrows), radii=0.006))

    def _on_PlantDiag(self, d) -> None:
        from kinopush.viz.scene import RGBA_MEASURED

        if d.tick % PLOT_EVERY:
            return
        self._time(d.tick)
        self._arrows("world/forces/measured", d, "f_hand_box_W", "f_foot_W", RGBA_MEASURED)
        h, f = np.asarray(d.f_hand_box_W), np.asarray(d.f_foot_W)
        self._forces(h, f, "plant")

    def _forces(self, h, f, src: str) -> None:
        for i, side in enumerate(("left", "right")):
            self._scalar(f"plots/hand_forces/{side}_x_{src}", h[3 * i])
            self._scalar(f"plots/hand_forces/{side}_z_{src}", h[3 * i + 2])
            self._scalar(f"plots/foot_forces/{side}_z_{src}", f[3 * i + 2])

    def _on_MpcWrench(self, w) -> None:
        from kinopush.viz.scene import RGBA_COMMANDED

        self._time(w.tick)
        self._arrows("world/forces/commanded", w, "F_hand_W", "F_foot_W", RGBA_COMMANDED)
        self._forces(np.asarray(w.F_hand_W), np.asarray(w.F_foot_W), "mpc")

    def _on_ControllerPreview(self, pv) -> None:
        import rerun as rr

        self._time(pv.tick)
        for name, field, rgba in (("com_path", "p_com_W", (255, 200, 0, 255)), ("com_ref", "p_com_ref_W", (0, 220, 120, 255)),
                                  ("box_path", "p_box_W", (255, 120, 0, 255)), ("box_ref", "p_box_ref_W", (0, 160, 255, 255))):
            pts = np.asarray(getattr(pv, field)).reshape(-1, 3)
            if len(pts) > 1:
                self._log(f"world/mpc/{name}", rr.LineStrips3D([pts], colors=[rgba], radii=0.004))
        feet = np.asarray(pv.p_foot_W).reshape(-1, 2, 3)
        on = np.asarray(pv.stance).reshape(-1, 2) > 0.5
        if feet.size:
            cols = np.array([[60, 200, 60, 255], [200, 60, 200, 255]])
            self._log("world/mpc/footholds", rr.Points3D(feet[on], colors=np.repeat(cols[None], len(feet), 0)[on],
                                                         radii=0.015))
        ref = np.asarray(pv.p_box_ref_W).reshape(-1, 3)
        if self.has_box and len(ref) and pv.phase == "push":
            self.rec.set_time(TIMELINE, duration=pv.tick * (self.dt or 1e-3) + pv.dt)
            self._scalar("plots/box_position/x_ref", ref[0, 0])
            self._scalar("plots/box_velocity/v_x_ref", pv.v_box_ref_W[0])

    def _on_ServiceStatus(self, s) -> None:
        import rerun as rr

        if s.message != "heartbeat":
            self._log("log/status", rr.TextLog(f"{s.service}: state {s.state} {s.message[:200]}"))


def _rot_wxyz(q) -> np.ndarray:
    from kinopush.robot import R_from_quat_wxyz

    return R_from_quat_wxyz(np.asarray(q, float))


def replay_into(logger: RerunLogger, run) -> None:
    """Log a recorded run (:class:`kinopush.viz.rundata.RunData`) in tick order."""
    if run.task is not None:
        logger.handle(run.task)
    # at equal ticks: the state first (the arrows start at its contact points), then the rest
    order = {"PlantState": 0, "PlantDiag": 1, "MpcWrench": 2, "ControllerPreview": 3}
    msgs = sorted(run.states + run.diags + run.wrenches + run.previews,
                  key=lambda m: (m.tick, order[m.TYPE.name]))
    for m in msgs:
        logger.handle(m)


def start_recording(*, save: Path | None, serve: bool, web_port: int, grpc_port: int):
    """A Rerun recording with its sinks: a gRPC server + the web viewer (``serve``) and/or a file.
    Returns (recording, viewer URL or None)."""
    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=None)
    sinks, url = [], None
    if serve:
        sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=grpc_port, server_memory_limit="2GiB"))
    if save is not None:
        sinks.append(rr.FileSink(str(save)))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint())
    rec.send_blueprint(blueprint())
    if serve:
        grpc_uri = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_uri)
        url = f"http://127.0.0.1:{web_port}/?url={grpc_uri}"
    return rec, url


def view_live(*, run: str, connect: str, rec, stop: threading.Event, startup_timeout: float = 60.0,
              on_done=None) -> RerunLogger:
    """Subscribe to ``kinopush/<run>/**`` through the router at ``connect`` and log every message
    until ``stop`` is set. ``on_done`` is called once when the plant reports done."""
    from kinopush.node import DONE, ERROR
    from kinopush.protocol import DecodeError, decode, load_manifest
    from kinopush.transport import ZenohTransport

    man = load_manifest()
    t = None
    deadline = time.monotonic() + startup_timeout
    log.info("waiting for a router at %s", connect)
    while t is None:
        try:
            t = ZenohTransport(connect=[connect])
        except Exception as exc:  # the router may not be up yet
            if time.monotonic() > deadline or stop.is_set():
                raise RuntimeError(f"kinopush view: cannot reach a router at {connect}: {exc}") from None
            stop.wait(0.5)
    log.info("connected to %s", connect)
    logger = RerunLogger(rec)
    q: queue.Queue = queue.Queue()
    dropped = [0]

    def on(key, payload):
        try:
            q.put(decode(payload))
        except DecodeError as exc:
            dropped[0] += 1
            if dropped[0] <= 10:
                log.warning("dropped undecodable message on %s: %s", key, exc)

    t.subscribe(f"kinopush/{run}/**", on)
    task_key = man.expr("supervisor", "task", run=run)
    log.info("waiting for the task on %s", task_key)
    have_task = False
    done_reported = False
    try:
        while not stop.is_set():
            if not have_task:
                payload = t.fetch_latched(task_key, timeout=0.5)
                if payload is not None:
                    q.put(decode(payload))
            try:
                msg = q.get(timeout=0.25)
            except queue.Empty:
                continue
            name = msg.TYPE.name
            if name == "Task":
                if have_task:
                    continue
                have_task = True
                from kinopush.tasks import approach_name, mode_name

                log.info("task received: %s (%s)", mode_name(msg), approach_name(msg))
            elif not have_task and name != "ServiceStatus":
                # the scene needs the task (box size): states before it wait in the queue
                q.put(msg)
                payload = t.fetch_latched(task_key, timeout=0.5)
                if payload is not None:
                    q.put(decode(payload))
                continue
            if name == "PlantState" and logger.counts.get("PlantState", 0) == 0:
                log.info("first state: tick %d", msg.tick)
            logger.handle(msg)
            if (name == "ServiceStatus" and msg.service == "plant" and msg.state in (DONE, ERROR)
                    and not done_reported):
                done_reported = True
                log.info("plant %s at tick %d: %s", "done" if msg.state == DONE else "error", msg.tick,
                         {k: v for k, v in logger.counts.items()})
                if on_done is not None:
                    on_done(logger)
    finally:
        t.close()
    return logger


def main_view(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kinopush view", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", type=Path, help="a run directory to replay (else: live, with --run)")
    ap.add_argument("--run", help="live: the run id whose keys to subscribe to")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="live: the run's router endpoint")
    ap.add_argument("--save", type=Path, help="also write the view to this .rrd file")
    ap.add_argument("--web-port", type=int, default=9090, help="web viewer HTTP port (default 9090)")
    ap.add_argument("--grpc-port", type=int, default=9876, help="Rerun gRPC port (default 9876)")
    ap.add_argument("--no-serve", action="store_true", help="serve no viewer (with --save: write the file and exit)")
    ap.add_argument("--exit-when-done", action="store_true",
                    help="live: exit once the run is over (default: keep serving until Ctrl-C)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s view %(levelname)s %(message)s")
    if (a.run_dir is None) == (a.run is None):
        ap.error("give a RUN_DIR to replay or --run ID to view live (not both)")
    if a.no_serve and a.save is None:
        ap.error("--no-serve needs --save")
    for name, port in (("--web-port", a.web_port), ("--grpc-port", a.grpc_port)):
        if not 1 <= port <= 65535:
            ap.error(f"{name} {port}: allowed in [1, 65535]")
    if a.run_dir is not None:
        from kinopush.viz.rundata import RunDataError, load_run
        from kinopush.viz.scene import Scene

        try:
            run = load_run(a.run_dir)
        except RunDataError as exc:
            print(f"kinopush view: {exc}", file=sys.stderr)
            return 2
    rec, url = start_recording(save=a.save, serve=not a.no_serve, web_port=a.web_port, grpc_port=a.grpc_port)
    if url:
        print(f"viewer: {url}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        if a.run_dir is not None:
            logger = RerunLogger(rec, dt=run.dt, scene=Scene.of_scenario(run.scenario))
            replay_into(logger, run)
            rec.flush()
            log.info("replayed %s: %s", a.run_dir, logger.counts)
            print("ready", flush=True)
            while not a.no_serve and not stop.wait(0.5):
                pass
        else:
            def done(_logger):
                rec.flush()
                print("done", flush=True)
                if a.exit_when_done or a.no_serve:
                    stop.set()
            view_live(run=a.run, connect=a.connect, rec=rec, stop=stop, on_done=done)
    except KeyboardInterrupt:
        pass
    rec.flush()
    if a.save is not None:
        rec.disconnect()
        print(f"wrote {a.save}", flush=True)
    return 0

if __name__ == "__main__":
    sys.exit(main_view())
