<!--
  gps_idg peg insertion: a PR2-like 7-DoF right arm holding a peg above a table with a square hole.

  Written for gps_idg from the published facts of the GPS peg-insertion experiment (joint axes,
  ranges, damping, armature, link lengths, peg and hole geometry); see docs/envs.md.
  Units: metres, radians, kilograms, seconds, newton metres.

  Collision filter: every geom has contype = conaffinity = 0 except the peg (contype 2) and the
  table pieces (conaffinity 2), so only the peg touches the table, the hole and the guide plates.
  The arm base body `arm_base` is moved by the task conditions (make_model(base_offset=...)).
-->
<mujoco model="gps_idg_peg_insertion">
  <compiler angle="radian" inertiafromgeom="true" autolimits="true"/>

  <!-- 0.01 s RK4, no gravity. Warm-starting is off so that one step is a pure function of
       (qpos, qvel, ctrl): finite differences and step_state do not depend on call history. -->
  <option timestep="0.01" integrator="RK4" gravity="0 0 0">
    <flag warmstart="disable"/>
  </option>

  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <joint armature="0.04" damping="1"/>
    <geom contype="0" conaffinity="0" condim="1" friction="0.5 0.005 0.0001" rgba="0.62 0.64 0.68 1"/>
    <site size="0.012" rgba="0.9 0.2 0.2 1"/>
    <motor ctrlrange="-100 100" ctrllimited="true"/>
    <default class="visual">
      <geom mass="0"/>
    </default>
    <default class="table">
      <geom type="box" conaffinity="2" rgba="0.45 0.33 0.22 1"/>
    </default>
    <default class="guide">
      <geom type="box" conaffinity="2" rgba="0.25 0.25 0.28 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.87" rgb2="0.72 0.74 0.78"
             width="256" height="256" mark="edge" markrgb="0.6 0.6 0.6"/>
    <material name="ground" texture="grid" texrepeat="6 6" reflectance="0.05"/>
    <material name="peg" rgba="0.85 0.55 0.25 1" specular="0.4"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.6 -0.8 1.6" dir="-0.4 0.6 -1" diffuse="0.7 0.7 0.7"/>
    <geom name="ground" type="plane" pos="0 0 -0.9" size="2 2 0.05" material="ground"/>
    <body name="workspace_centre" pos="0.05 0.1 -0.25"/>
    <body name="hole_centre" pos="0 0.3 -0.45"/>
    <camera name="side" pos="1.3 -0.7 0.35" mode="targetbody" target="workspace_centre"/>
    <camera name="hole" pos="0.3 0.62 -0.18" mode="targetbody" target="hole_centre"/>

    <!-- Table: top face z = -0.40; square hole 0.066 x 0.066 centred at (0, 0.3); hole floor
         z = -0.50 (depth 0.10). Four slabs frame the hole, a floor slab closes it. -->
    <geom name="table_px" class="table" pos=" 0.2165 0.3 -0.45" size="0.1835 0.3 0.05"/>
    <geom name="table_nx" class="table" pos="-0.2165 0.3 -0.45" size="0.1835 0.3 0.05"/>
    <geom name="table_py" class="table" pos="0 0.4665 -0.45" size="0.033 0.1335 0.05"/>
    <geom name="table_ny" class="table" pos="0 0.1335 -0.45" size="0.033 0.1335 0.05"/>
    <geom name="hole_floor" class="table" pos="0 0.3 -0.525" size="0.4 0.3 0.025" rgba="0.3 0.22 0.15 1"/>

    <!-- Guide plates: 4 mm thick, from the floor (z = -0.50) up to z = -0.42, tilted 0.05 rad so
         the hole narrows towards the floor (a funnel). Inner faces at the floor are 0.031 m from
         the hole axis: 3 mm clearance per side around the 0.028 m radius peg. -->
    <geom name="guide_px" class="guide" pos=" 0.035 0.3 -0.46" size="0.002 0.03 0.04" axisangle="0 1 0  0.05"/>
    <geom name="guide_nx" class="guide" pos="-0.035 0.3 -0.46" size="0.002 0.03 0.04" axisangle="0 1 0 -0.05"/>
    <geom name="guide_py" class="guide" pos="0  0.335 -0.46" size="0.03 0.002 0.04" axisangle="1 0 0 -0.05"/>
    <geom name="guide_ny" class="guide" pos="0  0.265 -0.46" size="0.03 0.002 0.04" axisangle="1 0 0  0.05"/>
    <site name="target_bottom" pos="0 0.3 -0.5" size="0.008" rgba="0.1 0.8 0.2 0.8"/>
    <site name="target_top" pos="0 0.3 -0.2" size="0.008" rgba="0.1 0.8 0.2 0.8"/>

    <!-- Arm root at (0, -0.188, 0) plus the condition's base offset (set by make_model). -->
    <body name="arm_base" pos="0 -0.188 0">
      <geom name="torso_column" class="visual" type="cylinder" pos="0 0 -0.45" size="0.07 0.42" rgba="0.35 0.36 0.4 1"/>
      <geom name="torso_cap" class="visual" type="box" pos="-0.05 0 0.02" size="0.09 0.09 0.05" rgba="0.35 0.36 0.4 1"/>

      <body name="shoulder_pan_link">
        <joint name="shoulder_pan" type="hinge" axis="0 0 1" range="-2.2854 1.7146" damping="10"/>
        <geom name="shoulder_pan_geom" type="cylinder" fromto="0 0 -0.12 0 0 0.12" size="0.075"/>

        <body name="shoulder_lift_link" pos="0.1 0 0">
          <joint name="shoulder_lift" type="hinge" axis="0 1 0" range="-0.5236 1.3963" damping="10"/>
          <geom name="shoulder_lift_geom" type="cylinder" fromto="0 -0.08 0 0 0.08 0" size="0.085"/>

          <body name="upper_arm_roll_link">
            <joint name="upper_arm_roll" type="hinge" axis="1 0 0" range="-3.9 0.8" damping="0.1"/>
            <geom name="upper_arm_geom" type="capsule" fromto="0.02 0 0 0.38 0 0" size="0.055"/>

            <body name="elbow_flex_link" pos="0.4 0 0">
              <joint name="elbow_flex" type="hinge" axis="0 1 0" range="-2.3213 0" damping="1"/>
              <geom name="elbow_geom" type="cylinder" fromto="0 -0.045 0 0 0.045 0" size="0.05"/>

              <body name="forearm_roll_link">
                <joint name="forearm_roll" type="hinge" axis="1 0 0" limited="false" damping="0.1"/>
                <geom name="forearm_geom" type="capsule" fromto="0.03 0 0 0.30 0 0" size="0.045"/>

                <body name="wrist_flex_link" pos="0.321 0 0">
                  <joint name="wrist_flex" type="hinge" axis="0 1 0" range="-2.094 0" damping="0.1"/>
                  <geom name="wrist_geom" type="cylinder" fromto="0 -0.025 0 0 0.025 0" size="0.025"/>

                  <body name="wrist_roll_link">
                    <joint name="wrist_roll" type="hinge" axis="1 0 0" limited="false" damping="0.1"/>
                    <geom name="palm_geom" type="box" pos="0.06 0 0" size="0.045 0.035 0.025"/>
                    <geom name="finger_l" type="capsule" fromto="0.1 0.03 0 0.18 0.034 0" size="0.009"/>
                    <geom name="finger_r" type="capsule" fromto="0.1 -0.03 0 0.18 -0.034 0" size="0.009"/>

                    <!-- Tool frame 0.18 m past the wrist; the peg is fixed to it along its z axis. -->
                    <body name="tool_frame" pos="0.18 0 0">
                      <geom name="peg" type="cylinder" fromto="0 0 -0.15 0 0 0.15" size="0.028"
                            density="2000" contype="2" material="peg" rgba="0.85 0.55 0.25 1"/>
                      <site name="peg_bottom" pos="0 0 -0.15"/>
                      <site name="peg_top" pos="0 0 0.15" rgba="0.2 0.3 0.9 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Policy torques (the action u) followed by the disturbance torques (v) on the same joints,
       unbounded, so that mjd_transitionFD gives d x'/d v. -->
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan"/>
    <motor name="shoulder_lift" joint="shoulder_lift"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll"/>
    <motor name="elbow_flex" joint="elbow_flex"/>
    <motor name="forearm_roll" joint="forearm_roll"/>
    <motor name="wrist_flex" joint="wrist_flex"/>
    <motor name="wrist_roll" joint="wrist_roll"/>
    <motor name="shoulder_pan_disturbance" joint="shoulder_pan" ctrllimited="false"/>
    <motor name="shoulder_lift_disturbance" joint="shoulder_lift" ctrllimited="false"/>
    <motor name="upper_arm_roll_disturbance" joint="upper_arm_roll" ctrllimited="false"/>
    <motor name="elbow_flex_disturbance" joint="elbow_flex" ctrllimited="false"/>
    <motor name="forearm_roll_disturbance" joint="forearm_roll" ctrllimited="false"/>
    <motor name="wrist_flex_disturbance" joint="wrist_flex" ctrllimited="false"/>
    <motor name="wrist_roll_disturbance" joint="wrist_roll" ctrllimited="false"/>
  </actuator>
</mujoco>
