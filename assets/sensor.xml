<!-- The tactile glance rig shared by every object set: an 8x8 cm Myrmex-like pad on a free body, held by a
     soft weld to a mocap target (the paper's cartesian impedance controller), facing down (-z).
     The pad's collision box is the rigid backing; its contact margin is the compliant layer (see
     docs/world.md), so contact force starts where the skin surface touches. Object geometry is added
     by hapticjax/world/scene.py. Units: m, kg, s. -->
<mujoco model="hapticjax_rig">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" iterations="8" ls_iterations="8" cone="pyramidal">
    <flag warmstart="enable"/>
  </option>
  <visual>
    <global offwidth="800" offheight="600" azimuth="120" elevation="-35"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.3 0.35 0.4" width="256" height="256"/>
    <material name="base" texture="grid" texrepeat="6 6"/>
    <material name="feature" rgba="0.85 0.6 0.3 1"/>
    <material name="pad" rgba="0.2 0.2 0.25 0.9"/>
    <material name="skin" rgba="0.2 0.5 0.9 0.6"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.2" dir="0 0 -1" directional="true"/>
    <!-- The base plate lies below the pad's lowest reachable point (the lower limit keeps the skin 1 cm
         above it), so it never collides: it takes no collision pair (a box-box narrowphase every step). -->
    <geom name="base" type="box" size="0.25 0.25 0.005" pos="0 0 -0.005" material="base" contype="0" conaffinity="0"/>
    <body name="target" mocap="true" pos="0 0 0.1"/>
    <body name="pad" pos="0 0 0.1" gravcomp="1">
      <freejoint name="pad"/>
      <!-- a large rotational inertia stands in for the arm's rotational stiffness: the pad stays level -->
      <inertial pos="0 0 0" mass="0.2" diaginertia="0.05 0.05 0.05"/>
      <geom name="pad" type="box" size="0.04 0.04 0.005" material="pad"
            contype="1" conaffinity="2" condim="3" margin="0.002" solref="0.01 1" solimp="0.0 0.95 0.002 0.5 2"/>
    </body>
  </worldbody>
  <equality>
    <weld name="controller" body1="pad" body2="target" solref="0.01 1"/>
  </equality>
</mujoco>
