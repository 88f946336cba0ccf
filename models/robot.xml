<!-- A two-wheeled differential-drive robot, reused for the robot and the target.

     tracker.world attaches this model twice (prefixes "robot_" and "target_"),
     sizes the wheels from the scenario (robot.wheel_radius_m, robot.wheelbase_m),
     sets the torque limits and recolours the target. The sizes written here are the
     defaults of tracker/scenario.py; code reads geometry and inertia back from the
     compiled model, never from this file.

     Body frame (REP-103): x forward, y left, z up; the chassis origin is on the
     wheel axle, so it sits one wheel radius above the floor. Each wheel turns about
     +y: a positive wheel speed rolls the robot forward. Each wheel has a visual
     tyre (a cylinder, no contacts) and a contact sphere (one contact point under the
     hub). Collision bits: robot geoms have contype 2 / conaffinity 1, so they touch
     the floor (contype 1 / conaffinity 2) but never each other, or the other robot. -->
<mujoco model="robot">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="robot">
      <geom contype="2" conaffinity="1"/>
      <default class="wheel">
        <!-- damping: motor back-EMF and bearing losses; armature: the motor rotor
             seen through its gearbox. Both enter the wheel-speed PI design. -->
        <joint type="hinge" axis="0 1 0" damping="0.005" armature="0.0005"/>
        <!-- The tyre you see: 25 mm wide, it carries the wheel's mass and inertia but
             touches nothing (a cylinder on its side touches the floor at both edges,
             and the two points scrub against each other in every turn). -->
        <geom type="cylinder" quat="0.70710678 0.70710678 0 0" contype="0" conaffinity="0"
              material="tyre_rubber"/>
        <default class="tyre_contact">
          <!-- What touches the floor: a sphere of the wheel's radius on the hub, so one
               contact point right under the hub, the rolling radius is the wheel radius
               and the wheelbase is the distance between the two contact points. Massless
               and invisible (alpha 0, group 3). Friction is tiny on purpose: a contact
               takes the larger friction of its two geoms, so the floor or patch under the
               wheel decides. condim 3: no torsional friction at a point contact. -->
          <geom type="sphere" quat="1 0 0 0" contype="2" conaffinity="1" condim="3"
                friction="1e-6 1e-6 1e-7" mass="0" group="3" rgba="0 0 0 0" material=""/>
        </default>
      </default>
      <default class="caster">
        <!-- Frictionless whatever the floor: condim 1 and a higher priority. -->
        <geom type="sphere" size="0.02" condim="1" priority="1" friction="0 0 0" mass="0.05"
              material="caster_steel"/>
      </default>
      <default class="motor">
        <!-- The wheel-speed PI as the actuator's own dynamics: the control is the
             wheel-speed target w_ref (rad/s), the activation a integrates it
             (dyntype integrator, da/dt = w_ref), and the torque is
             ki a - ki q - kp dq/dt = kp (w_ref - w) + ki I, clamped to forcerange,
             with the integral I = a - q - (kp/ki) w_ref. tracker.world sets
             gainprm = ki and biasprm = (0, -ki, -kp) from the python-control design
             and keeps I within the torque limit (anti-windup) once per control step.
             The values here are placeholders the compiler needs. -->
        <general dyntype="integrator" gaintype="fixed" biastype="affine" gainprm="1"
                 biasprm="0 -1 0" gear="1" forcerange="-0.6 0.6"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="body_paint" rgba="0.15 0.35 0.85 1"/>
    <material name="tyre_rubber" rgba="0.08 0.08 0.08 1"/>
    <material name="caster_steel" rgba="0.7 0.7 0.72 1"/>
    <material name="heading_mark" rgba="0.95 0.95 0.95 1"/>
  </asset>

  <worldbody>
    <body name="chassis" pos="0 0 0.05" childclass="robot">
      <freejoint name="root"/>
      <geom name="chassis_box" type="box" size="0.15 0.12 0.025" pos="0 0 0.01" mass="2.0"
            material="body_paint"/>
      <geom name="heading_arrow" type="box" size="0.05 0.01 0.002" pos="0.08 0 0.037"
            contype="0" conaffinity="0" mass="0.001" material="heading_mark"/>
      <geom name="front_caster" class="caster" pos="0.12 0 -0.03"/>
      <geom name="back_caster" class="caster" pos="-0.12 0 -0.03"/>
      <site name="imu" pos="0 0 0"/>
      <!-- Looks straight down from 3 m, following the robot (world-aligned: track). -->
      <camera name="follow" mode="track" pos="0 0 3" xyaxes="1 0 0 0 1 0" fovy="60"/>
      <site name="left_hub" pos="0 0.15 0"/>
      <site name="right_hub" pos="0 -0.15 0"/>
      <body name="left_wheel" pos="0 0.15 0">
        <joint name="left_wheel_joint" class="wheel"/>
        <geom name="left_tyre" class="wheel" size="0.05 0.0125" mass="0.2"/>
        <geom name="left_tyre_contact" class="tyre_contact" size="0.05"/>
      </body>
      <body name="right_wheel" pos="0 -0.15 0">
        <joint name="right_wheel_joint" class="wheel"/>
        <geom name="right_tyre" class="wheel" size="0.05 0.0125" mass="0.2"/>
        <geom name="right_tyre_contact" class="tyre_contact" size="0.05"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="left_motor" class="motor" joint="left_wheel_joint"/>
    <general name="right_motor" class="motor" joint="right_wheel_joint"/>
  </actuator>

  <sensor>
    <jointpos name="left_encoder" joint="left_wheel_joint"/>
    <jointpos name="right_encoder" joint="right_wheel_joint"/>
    <jointvel name="left_wheel_speed" joint="left_wheel_joint"/>
    <jointvel name="right_wheel_speed" joint="right_wheel_joint"/>
    <gyro name="gyro" site="imu"/>
    <velocimeter name="left_hub_velocity" site="left_hub"/>
    <velocimeter name="right_hub_velocity" site="right_hub"/>
  </sensor>
</mujoco>
