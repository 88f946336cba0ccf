<!-- The world the robot and the target drive in: floor, lights, a top-down camera.

     tracker.world.compile_model loads this file, sets the physics options and the
     floor friction from the scenario, adds [[physics.patches]] as thin boxes of
     other friction ("ice" below the floor's friction, "carpet" above), [[obstacles]] as
     static cylinders and boxes (material obstacle_stone), attaches
     models/robot.xml twice (robot_, target_) and moves the camera over the scene.
     The offscreen buffer is sized for 1280x960 video (and up to 1920x1440). -->
<mujoco model="tracker_scene">
  <compiler angle="radian" autolimits="true"/>
  <!-- Euler: semi-implicit, with joint damping taken implicitly (eulerdamp), which is
       all implicitfast adds for this model's passive forces (the two gave the same
       bits with torque motors). The difference is the wheel motors' speed term
       -kp dq/dt: Euler applies it explicitly, held over the step, as the sampled PI of
       the python-control design does (implicitfast would take it implicitly, and the
       speed step overshoots 18 % instead of the design's 15 %). -->
  <option timestep="0.002" integrator="Euler" cone="elliptic" impratio="10"/>

  <visual>
    <global offwidth="1920" offheight="1440"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <map znear="0.01" zfar="500"/>
  </visual>

  <asset>
    <texture name="sky_gradient" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9"
             rgb2="0.1 0.12 0.15" width="256" height="256"/>
    <texture name="floor_grid" type="2d" builtin="checker" rgb1="0.62 0.62 0.6"
             rgb2="0.54 0.54 0.52" mark="edge" markrgb="0.4 0.4 0.4" width="512" height="512"/>
    <material name="floor_tiles" texture="floor_grid" texrepeat="1 1" texuniform="true"
              reflectance="0.05"/>
    <material name="ice_sheet" rgba="0.55 0.8 1.0 1" reflectance="0.3"/>
    <material name="carpet_pile" rgba="0.55 0.3 0.2 1"/>
    <material name="obstacle_stone" rgba="0.5 0.47 0.42 1" reflectance="0.02"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 30" dir="0.2 0.3 -1" castshadow="true"
           diffuse="0.6 0.6 0.6"/>
    <light name="fill" directional="true" pos="0 0 30" dir="-0.3 -0.2 -1" castshadow="false"
           diffuse="0.2 0.2 0.2"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor_tiles" contype="1"
          conaffinity="2" friction="1 0.005 0.0001"/>
    <camera name="top_down" pos="5 5 25" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>
