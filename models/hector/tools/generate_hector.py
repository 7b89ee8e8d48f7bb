"""Write ../hector.xml from the reference numbers of the public HECTOR description.

Run once when the robot changes: ``python models/hector/tools/generate_hector.py``.
The output is committed; MuJoCo and Pinocchio both load that file, never this script.

Each moving body of our model merges the reference's fixed-joint links (motor "trans"
links) into one inertial, by the parallel-axis theorem, so the mass distribution is the
reference's while the tree has one body per joint. Joint zeros are a straight leg and a
hanging arm (the reference bakes the nominal 45/-90/45 degree bend into its URDF origins);
the nominal bend is the ``home`` keyframe instead.

Every part that can touch a box has a collision geom, taken from the reference's <collision>
elements (motor housings "trans", thigh, calf, foot, arm links; see README.md): density 0, so
the reference's mass and inertia (the explicit <inertial>) stay as they are.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DEG = np.pi / 180.0


def merge(parts):
    """parts: list of (mass, com[3], inertia_diag_or_full[3x3]) in the body frame."""
    m = sum(p[0] for p in parts)
    c = sum(p[0] * np.asarray(p[1], float) for p in parts) / m
    inertia = np.zeros((3, 3))
    for mi, ci, Ii in parts:
        Ii = np.diag(Ii) if np.ndim(Ii) == 1 else np.asarray(Ii, float)
        d = np.asarray(ci, float) - c
        inertia += Ii + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return m, c, inertia


def inertial(parts) -> str:
    m, c, I = merge(parts)
    full = (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])
    return (f'<inertial pos="{c[0]:.6f} {c[1]:.6f} {c[2]:.6f}" mass="{m:.6f}" '
            f'fullinertia="{" ".join(f"{v:.9g}" for v in full)}"/>')


TRANS = (0.65, np.array([0.00043875, 0.00043875, 0.000658125]))  # motor housing, axis z
TRANS_Y = (0.65, np.array([0.00043875, 0.000658125, 0.00043875]))  # motor housing, axis y


def leg(side: str, s: int) -> str:
    hip = [(0.224, (0.025109, -0.002292 * s, -0.024732), [2.104e-6, 5.354e-6, 7.416e-6]),
           (TRANS[0], (0.079, 0.015 * s, -0.0705), [0.000658125, 0.00043875, 0.00043875])]  # hip-roll motor, axis x
    roll = [(0.095, (-0.033217, -0.010231 * s, 0.0), [5.1083e-5, 1.39825e-5, 9.3473e-5]),
            (TRANS_Y[0], (-0.06, -0.015 * s, 0.0), TRANS_Y[1])]
    thigh = [(0.642, (-0.000147, 0.01991 * s, -0.081117), [0.004437615, 0.004788512, 0.000661818]),
             (TRANS_Y[0], (0.0, 0.0625 * s, 0.0), TRANS_Y[1]),
             (TRANS_Y[0], (0.0, -0.0225 * s, -0.097), TRANS_Y[1])]
    calf = [(0.303, (0.0, 0.020417 * s, -0.1141), [0.001911, 0.00191038, 6.8352e-5])]
    foot = [(0.214, (0.010569, 0.0, -0.017118), [5.7298e-5, 0.000290752, 0.000249491])]
    yaw_rng = "-30 30"
    roll_rng = "-18 18"
    return f"""
      <body name="{side}_hip_yaw_link" pos="0 {0.047 * s:.4f} -0.1265">
        {inertial(hip)}
        <joint name="{side}_hip_yaw" class="hip_yaw" range="{yaw_rng}"/>
        <geom name="{side}_hip_roll_motor" class="shell" type="cylinder" size="0.045 0.02" pos="0.079 {0.015 * s:.4f} -0.0705" quat="0.7071068 0 0.7071068 0"/>
        <body name="{side}_hip_roll_link" pos="0.0465 {0.015 * s:.4f} -0.0705">
          {inertial(roll)}
          <joint name="{side}_hip_roll" class="hip_roll" range="{roll_rng}"/>
          <geom name="{side}_hip_pitch_motor" class="shell" type="cylinder" size="0.045 0.02" pos="-0.06 {-0.015 * s:.4f} 0" quat="0.7071068 0.7071068 0 0"/>
          <body name="{side}_thigh" pos="-0.06 {0.018 * s:.4f} 0">
            {inertial(thigh)}
            <joint name="{side}_hip_pitch" class="hip_pitch"/>
            <site name="{side}_hip" class="marker"/>
            <geom name="{side}_thigh" class="shell" type="box" size="0.03 0.0175 0.09" pos="0 {0.0175 * s:.4f} -0.09"/>
            <geom name="{side}_thigh_motor1" class="shell" type="cylinder" size="0.045 0.02" pos="0 {0.0625 * s:.4f} 0" quat="0.7071068 0.7071068 0 0"/>
            <geom name="{side}_thigh_motor2" class="shell" type="cylinder" size="0.045 0.02" pos="0 {-0.0225 * s:.4f} -0.097" quat="0.7071068 0.7071068 0 0"/>
            <body name="{side}_calf" pos="0 0 -0.22">
              {inertial(calf)}
              <joint name="{side}_knee" class="knee"/>
              <geom name="{side}_calf" class="shell" type="capsule" size="0.015" fromto="0 0 0 0 0 -0.22"/>
              <body name="{side}_foot" pos="0 0 -0.22">
                {inertial(foot)}
                <joint name="{side}_ankle" class="ankle"/>
                <geom name="{side}_foot" class="foot"/>
                <geom name="{side}_foot_upper" class="shell" type="box" size="0.075 0.01 0.01" pos="0.01 0 -0.01"/>
                <site name="{side}_foot" class="marker" pos="0 0 -0.04"/>
                <site name="{side}_toe" class="marker" pos="0.09 0 -0.04"/>
                <site name="{side}_heel" class="marker" pos="-0.06 0 -0.04"/>
              </body>
            </body>
          </body>
        </body>
      </body>"""


def arm(side: str, s: int) -> str:
    # Reference arm masses are 0.1 x commented-out values; we take half of the commented
    # values so the whole robot weighs 16.7 kg (reference SRBD: 16.4 kg, paper: 17 kg).
    pitch = [(0.548, (-0.001568, -0.008134 * s, 0.000864), [0.000822113 / 2, 0.000983196 / 2, 0.000864753 / 2])]
    roll = [(0.764, (-0.000482, 0.02001 * s, -0.031996), [0.00991611 / 2, 0.009280083 / 2, 0.00178256 / 2])]
    elbow = [(0.1205, (-0.002196, -0.000381 * s, -0.12338), [0.006181961 / 2, 0.006196546 / 2, 3.4774e-5 / 2])]
    roll_rng = "-15 90" if s > 0 else "-90 15"
    return f"""
      <body name="{side}_shoulder_pitch_link" pos="0 {0.047 * s:.4f} 0.1725">
        {inertial(pitch)}
        <joint name="{side}_shoulder_pitch" class="shoulder_pitch"/>
        <geom name="{side}_shoulder_motor" class="shell" type="cylinder" size="0.041 0.04" pos="0 {0.03 * s:.4f} 0" quat="0.7071068 0.7071068 0 0"/>
        <body name="{side}_upper_arm" pos="0 {0.0723 * s:.4f} 0">
          {inertial(roll)}
          <joint name="{side}_shoulder_roll" class="shoulder_roll" range="{roll_rng}"/>
          <site name="{side}_shoulder" class="marker"/>
          <geom name="{side}_upper_arm" class="shell" type="box" size="0.0215 0.017 0.1025" pos="0 0 -0.1025"/>
          <body name="{side}_forearm" pos="0 0 -0.205">
            {inertial(elbow)}
            <joint name="{side}_elbow" class="elbow"/>
            <geom name="{side}_forearm" class="shell" type="capsule" size="0.012" fromto="0 0 0 0 0 -0.22"/>
            <geom name="{side}_hand" class="hand" pos="0 0 -0.24"/>
            <site name="{side}_hand" class="marker" pos="0 0 -0.24"/>
          </body>
        </body>
      </body>"""


def main() -> None:
    trunk = inertial([(5.7, (0, 0, 0), [0.0463619, 0.036636, 0.024569])])
    joints = ["hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle"]
    arms = ["shoulder_pitch", "shoulder_roll", "elbow"]
    names = [f"{sd}_{j}" for sd in ("left", "right") for j in joints] + \
            [f"{sd}_{j}" for sd in ("left", "right") for j in arms]
    actuators = "\n".join(
        f'    <motor name="{n}" joint="{n}" class="{"knee" if n.endswith("knee") else "motor"}"/>' for n in names)
    home_leg = "0 0 {} {} {}".format(45 * DEG, -90 * DEG, 45 * DEG)
    home_arm_l = "{} {} {}".format(-20 * DEG, 5 * DEG, -90 * DEG)
    home_arm_r = "{} {} {}".format(-20 * DEG, -5 * DEG, -90 * DEG)
    qpos = f"0 0 0.5485 1 0 0 0 {home_leg} {home_leg} {home_arm_l} {home_arm_r}"
    xml = f"""<!-- HECTOR humanoid (5-DoF legs, 3-DoF arms) for kinopush. Generated by tools/generate_hector.py
     from the public HECTOR description (DRCL-USC Hector_Simulation, BSD-3-Clause); see README.md. -->
<mujoco model="hector">
  <compiler angle="degree" autolimits="true"/>

  <!-- Elliptic friction cones with impratio 10: with MuJoCo's default pyramidal cones the soft
       contacts let a loaded hand creep down the box face (1.4 cm/s on the 10 kg push: hands
       0.42 -> 0.28 m in 10 s, trunk pitch 9 deg), which friction mu_hand 0.8 would not allow.
       impratio > 1 makes the frictional constraint stiffer than the normal one (MuJoCo docs). -->
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <default>
    <default class="hector">
      <joint damping="0.1" armature="0.01" frictionloss="0" limited="true"/>
      <motor ctrlrange="-33.5 33.5"/>
      <geom contype="2" conaffinity="1" condim="3" friction="1.0 0.02 0.001" solref="0.005 1"/>
      <site group="4" size="0.01" rgba="1 0 0 1"/>
      <!-- Collision bits: 1 = the environment (floor, box), 4 = objects only (the box).
           Feet, hands and trunk (this default) touch the floor and the box; the body shells (motor
           housings, links) touch only objects: a leg on the floor is a fall, and walking must not
           gain contacts. No robot geom collides with another (none did before the shells). -->
      <default class="shell">
        <geom contype="4" conaffinity="0" group="2" density="0" rgba="0.85 0.45 0.1 1"/>
      </default>
      <default class="foot">
        <!-- Line foot: toe 0.09 m, heel 0.06 m from the ankle axis, sole 0.04 m below it. -->
        <geom type="capsule" size="0.01" fromto="-0.06 0 -0.03 0.09 0 -0.03" rgba="0.2 0.2 0.2 1" density="0"/>
      </default>
      <default class="hand">
        <geom type="sphere" size="0.025" rgba="0.2 0.2 0.2 1" density="0" friction="0.8 0.02 0.001"/>
      </default>
      <default class="marker">
        <site/>
      </default>
      <default class="hip_yaw"><joint axis="0 0 1"/></default>
      <default class="hip_roll"><joint axis="1 0 0"/></default>
      <default class="hip_pitch"><joint axis="0 1 0" range="-120 120"/></default>
      <default class="knee">
        <joint axis="0 1 0" range="-160 -15"/>
        <motor ctrlrange="-67 67"/>
      </default>
      <default class="ankle"><joint axis="0 1 0" range="-75 75"/></default>
      <default class="shoulder_pitch"><joint axis="0 1 0" range="-90 90"/></default>
      <default class="shoulder_roll"><joint axis="1 0 0"/></default>
      <default class="elbow"><joint axis="0 1 0" range="-150 -10"/></default>
      <default class="motor"/>
    </default>
  </default>

  <custom>
    <!-- A1 motor speed limit, rad/s (MuJoCo does not enforce it; controllers read it). -->
    <numeric name="joint_velocity_limit" data="21"/>
  </custom>

  <worldbody>
    <body name="trunk" pos="0 0 0.5485" childclass="hector">
      <freejoint name="floating_base"/>
      {trunk}
      <geom name="trunk" type="box" size="0.0625 0.095 0.124" rgba="0.9 0.9 0.9 1" density="0"/>
      <site name="imu" class="marker"/>
{leg("left", 1)}
{leg("right", -1)}
{arm("left", 1)}
{arm("right", -1)}
    </body>
  </worldbody>

  <actuator>
{actuators}
  </actuator>

  <keyframe>
    <!-- Nominal stance of the reference: hip pitch 45, knee -90, ankle 45 degrees; trunk at 0.55 m. -->
    <key name="home" qpos="{qpos}" ctrl="{" ".join(["0"] * 16)}"/>
  </keyframe>
</mujoco>
"""
    # the keyframe is in radians even with angle="degree" (qpos is never converted)
    out = Path(__file__).resolve().parents[1] / "hector.xml"
    out.write_text(xml)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
