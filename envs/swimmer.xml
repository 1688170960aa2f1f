<!--
  Three-link planar swimmer in a viscous medium (the task of Gym's Swimmer;
  Coulom 2002, Purcell's three-link swimmer), written for MuJoCo MJX.

  Three capsule links of length 1 and radius 0.1 (density 1000) form a chain
  along -x: the front link ("torso") carries the free planar root (slide x,
  slide y, hinge about z) at its front tip; two actuated hinges join it to the
  middle and back links. The swimmer moves only through the medium: MuJoCo's
  default inertia-box fluid model, set by <option viscosity density>, gives a
  linear (Stokes) drag from the viscosity and an anisotropic quadratic drag
  from the medium density; the anisotropy is what lets an undulating gait
  push the body forward. No geom collides with anything (contype and
  conaffinity 0), so the only constraints are the two joint limits.
-->
<mujoco model="ppo_jax_swimmer">
  <compiler angle="degree" autolimits="true" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="Euler" viscosity="0.1" density="4000"/>

  <default>
    <geom type="capsule" size="0.1" density="1000" contype="0" conaffinity="0"
          rgba="0.8 0.6 0.4 1"/>
    <joint armature="0.1"/>
    <motor ctrlrange="-1 1" gear="150"/>
  </default>

  <worldbody>
    <light directional="true" pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.1" size="40 40 0.1"
          rgba="0.8 0.9 0.8 1"/>
    <body name="torso" pos="0 0 0">
      <camera name="track" mode="trackcom" pos="0 -3 3" xyaxes="1 0 0 0 1 1"/>
      <joint name="root_x" type="slide" axis="1 0 0"/>
      <joint name="root_y" type="slide" axis="0 1 0"/>
      <joint name="root_rot" type="hinge" axis="0 0 1"/>
      <geom name="torso_geom" fromto="0 0 0 -1 0 0"/>
      <body name="mid" pos="-1 0 0">
        <joint name="joint_1" type="hinge" axis="0 0 1" range="-100 100"/>
        <geom name="mid_geom" fromto="0 0 0 -1 0 0"/>
        <body name="back" pos="-1 0 0">
          <joint name="joint_2" type="hinge" axis="0 0 1" range="-100 100"/>
          <geom name="back_geom" fromto="0 0 0 -1 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor_1" joint="joint_1"/>
    <motor name="motor_2" joint="joint_2"/>
  </actuator>
</mujoco>
