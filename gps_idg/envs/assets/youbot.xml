<!--
  gps_idg youbot: the KUKA youBot's mecanum base on a planar joint (x, y, yaw) in a 4 x 4 m arena.

  Written for gps_idg. Units: metres, radians, kilograms, seconds, newton metres.
  The base's generalised forces come from four wheel-torque actuators with a site transmission at
  the base frame: a constant gear [B_i1, B_i2, 0, 0, 0, B_i3] / r in the base frame is exactly the
  i-th row of the seed paper's B(theta)^T / r in world coordinates. make_model() rewrites the
  gears, the base inertia and the custom numbers below from the constants in gps_idg/envs/youbot.py;
  the values written here are the defaults, so this file also loads on its own.

  Actuators: wheel_i (action u, +-2 N m), wheel_i_disturbance (v, unbounded) and
  wheel_i_friction (set every substep by the physics from the wheel speed: Coulomb friction
  smoothed by tanh). The wheels, rollers and arm are visual: no contacts, no wheel joints.
-->
<mujoco model="gps_idg_youbot">
  <compiler angle="radian" autolimits="true"/>

  <!-- 0.02 s semi-implicit Euler; contacts off (the base moves on its planar joint only). -->
  <option timestep="0.02" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <custom>
    <numeric name="wheel_radius" data="0.05"/>
    <numeric name="wheel_friction" data="1 1 1 1"/>
    <numeric name="friction_smoothing" data="1"/>
  </custom>

  <visual>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" mass="0" rgba="0.2 0.2 0.22 1"/>
    <general ctrlrange="-2 2" ctrllimited="true"/>
    <default class="wall">
      <geom type="box" rgba="0.55 0.57 0.6 1"/>
    </default>
    <default class="wheel">
      <geom type="cylinder" size="0.05 0.025" euler="1.5707963 0 0" rgba="0.12 0.12 0.12 1"/>
    </default>
    <default class="roller">
      <geom type="box" size="0.052 0.004 0.027" rgba="0.7 0.7 0.72 1"/>
    </default>
    <default class="arm">
      <geom type="capsule" rgba="0.95 0.55 0.1 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.86 0.88" rgb2="0.75 0.77 0.8"
             width="256" height="256" mark="edge" markrgb="0.65 0.65 0.65"/>
    <material name="ground" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 -1 5" dir="0 0.2 -1" diffuse="0.7 0.7 0.7"/>
    <geom name="ground" type="plane" size="2 2 0.05" material="ground"/>
    <geom name="wall_front" class="wall" pos=" 2.05 0 0.1" size="0.05 2.1 0.1"/>
    <geom name="wall_back" class="wall" pos="-2.05 0 0.1" size="0.05 2.1 0.1"/>
    <geom name="wall_left" class="wall" pos="0  2.05 0.1" size="2.0 0.05 0.1"/>
    <geom name="wall_right" class="wall" pos="0 -2.05 0.1" size="2.0 0.05 0.1"/>
    <geom name="goal" type="cylinder" pos="1.5 1.5 0.002" size="0.1 0.002" rgba="1 0.5 0.1 0.6"/>
    <geom name="goal_box" type="box" pos="1.5 1.5 0.06" size="0.04 0.04 0.06" rgba="1 0.5 0.1 1"/>
    <camera name="overhead" pos="0 0 5.4" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <camera name="perspective" pos="-3.6 0 2.8" xyaxes="0 -1 0 0.6 0 0.8" fovy="50"/>

    <!-- Base frame at wheel-axle height; qpos = (x, y, yaw) of this frame. -->
    <body name="base" pos="0 0 0.05">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="47.92" diaginertia="2 2 3.735"/>
      <site name="base_frame" size="0.02" rgba="0.9 0.2 0.2 1"/>
      <camera name="chase" mode="track" pos="-1.6 0 1.0" xyaxes="0 -1 0 0.5 0 0.87"/>
      <!-- Videos: follows the base's centre of mass from behind-right and above (fixed world
           orientation), wide enough to keep a goal up to about 2 m away in the frame. -->
      <camera name="track" mode="trackcom" pos="0 -2.0 2.4" xyaxes="1 0 0 0 0.768 0.64" fovy="60"/>
      <geom name="chassis" type="box" pos="0 0 0.045" size="0.27 0.115 0.045" rgba="0.95 0.55 0.1 1"/>
      <geom name="deck" type="box" pos="0 0 0.095" size="0.25 0.1 0.005" rgba="0.15 0.15 0.17 1"/>

      <!-- Wheels 1 front-left, 2 rear-left, 3 rear-right, 4 front-right at (+-a, +-b). The
           roller stripes show each wheel's roller direction at the ground contact. -->
      <geom name="wheel_1" class="wheel" pos=" 0.19  0.145 0"/>
      <geom name="wheel_2" class="wheel" pos="-0.19  0.145 0"/>
      <geom name="wheel_3" class="wheel" pos="-0.19 -0.145 0"/>
      <geom name="wheel_4" class="wheel" pos=" 0.19 -0.145 0"/>
      <geom name="roller_1" class="roller" pos=" 0.19  0.145 0" euler="0 0  0.7853982"/>
      <geom name="roller_2" class="roller" pos="-0.19  0.145 0" euler="0 0 -0.7853982"/>
      <geom name="roller_3" class="roller" pos="-0.19 -0.145 0" euler="0 0  0.7853982"/>
      <geom name="roller_4" class="roller" pos=" 0.19 -0.145 0" euler="0 0 -0.7853982"/>

      <!-- The 5-DoF arm, rigid on the base in a folded pose (visual only). -->
      <geom name="arm_mount" type="cylinder" pos="0.16 0 0.12" size="0.06 0.02" rgba="0.2 0.2 0.22 1"/>
      <geom name="arm_link_1" class="arm" fromto="0.16 0 0.14 0.16 0 0.28" size="0.04"/>
      <geom name="arm_link_2" class="arm" fromto="0.16 0 0.28 0.02 0 0.42" size="0.035"/>
      <geom name="arm_link_3" class="arm" fromto="0.02 0 0.42 0.12 0 0.52" size="0.03"/>
      <geom name="arm_link_4" class="arm" fromto="0.12 0 0.52 0.2 0 0.46" size="0.025"/>
      <geom name="gripper_l" type="box" pos="0.23 0.02 0.43" size="0.008 0.005 0.03" rgba="0.2 0.2 0.22 1"/>
      <geom name="gripper_r" type="box" pos="0.23 -0.02 0.43" size="0.008 0.005 0.03" rgba="0.2 0.2 0.22 1"/>
    </body>
  </worldbody>

  <actuator>
    <general name="wheel_1" site="base_frame" gear="-20 -20 0 0 0 -0.9"/>
    <general name="wheel_2" site="base_frame" gear="-20  20 0 0 0 -0.9"/>
    <general name="wheel_3" site="base_frame" gear=" 20  20 0 0 0 -0.9"/>
    <general name="wheel_4" site="base_frame" gear=" 20 -20 0 0 0 -0.9"/>
    <general name="wheel_1_disturbance" site="base_frame" gear="-20 -20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_2_disturbance" site="base_frame" gear="-20  20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_3_disturbance" site="base_frame" gear=" 20  20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_4_disturbance" site="base_frame" gear=" 20 -20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_1_friction" site="base_frame" gear="-20 -20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_2_friction" site="base_frame" gear="-20  20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_3_friction" site="base_frame" gear=" 20  20 0 0 0 -0.9" ctrllimited="false"/>
    <general name="wheel_4_friction" site="base_frame" gear=" 20 -20 0 0 0 -0.9" ctrllimited="false"/>
  </actuator>
</mujoco>
