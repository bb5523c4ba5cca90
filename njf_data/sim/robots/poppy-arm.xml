<!-- A 6-DoF arm modelled on the Poppy Ergo Jr: 3D-printed links between six
     small Dynamixel XL-320-like position servos (stall torque about 0.39 N m,
     compliant P control, geared rotor inertia as armature). Reach from the
     shoulder is about 25 cm, the tool tip stands 33 cm above the table at home.
     Joint axes follow the Ergo Jr: m1 base yaw, m2/m3 pitch, m4 roll along the
     forearm, m5/m6 pitch. Units: metres, radians, kilograms. -->
<mujoco model="poppy-arm">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <!-- Cheap servos: a dead band of 1 degree (+-0.5) at every joint and a
         little jerk (random overshoot, std in degrees) while moving. The sim
         applies both in its command path (njf_data/sim/robot.py). -->
    <numeric name="njf_backlash_deg" data="1.0"/>
    <numeric name="njf_jerk_deg" data="1.5"/>
  </custom>

  <default>
    <!-- Contacts off: the safe ranges keep the arm off the table, and
         contact-free settling is deterministic. -->
    <geom contype="0" conaffinity="0"/>
    <joint damping="0.02" armature="0.002"/>
    <position kp="6" kv="0.12" forcerange="-0.39 0.39"/>
    <default class="servo">
      <!-- XL-320 case: 24 x 36 x 27 mm, 16.7 g. -->
      <geom type="box" density="720" rgba="0.12 0.12 0.13 1"/>
    </default>
    <default class="printed">
      <!-- Hollow FDM prints are light. -->
      <geom density="400" rgba="0.95 0.55 0.15 1"/>
    </default>
    <default class="printed_light">
      <geom density="400" rgba="0.92 0.92 0.88 1"/>
    </default>
  </default>

  <worldbody>
    <body name="base">
      <geom name="base_plate" class="printed_light" type="box" size="0.045 0.045 0.003" pos="0 0 0.003"/>
      <geom name="m1_case" class="servo" size="0.012 0.018 0.0135" pos="0 0 0.0195"/>

      <body name="link1" pos="0 0 0.036">
        <joint name="m1" axis="0 0 1" range="-2.62 2.62"/>
        <geom name="m1_horn" class="printed_light" type="cylinder" size="0.011 0.002" pos="0 0 0.002"/>
        <geom name="link1_bracket" class="printed" type="box" size="0.016 0.007 0.012" pos="0 0 0.014"/>
        <geom name="m2_case" class="servo" size="0.018 0.0135 0.012" pos="0 0 0.038"/>
        <site name="njf_marker_base_top" pos="0.016 0 0.014" size="0.003"/>

        <body name="link2" pos="0 0 0.045">
          <joint name="m2" axis="0 1 0" range="-1.75 1.75"/>
          <geom name="upper_arm" class="printed" type="box" size="0.006 0.016 0.028" pos="0 0 0.028"/>
          <geom name="m3_case" class="servo" size="0.018 0.0135 0.012" pos="0 0 0.054"/>
          <site name="njf_marker_shoulder" pos="0.006 0 0.012" size="0.003"/>
          <site name="njf_marker_upper_arm" pos="0 0.016 0.03" size="0.003"/>

          <body name="link3" pos="0 0 0.058">
            <joint name="m3" axis="0 1 0" range="-1.75 1.75"/>
            <geom name="elbow_bracket" class="printed_light" type="box" size="0.014 0.006 0.008" pos="0 0 0.008"/>
            <geom name="m4_case" class="servo" size="0.012 0.0135 0.018" pos="0 0 0.028"/>
            <site name="njf_marker_elbow" pos="0.014 0 0.008" size="0.003"/>
            <site name="njf_marker_forearm" pos="0.012 0 0.03" size="0.003"/>

            <body name="link4" pos="0 0 0.046">
              <joint name="m4" axis="0 0 1" range="-2.62 2.62"/>
              <geom name="forearm" class="printed" type="box" size="0.015 0.006 0.018" pos="0 0 0.018"/>
              <geom name="m5_case" class="servo" size="0.018 0.0135 0.012" pos="0 0 0.042"/>
              <site name="njf_marker_wrist_roll" pos="0.015 0 0.016" size="0.003"/>

              <body name="link5" pos="0 0 0.045">
                <joint name="m5" axis="0 1 0" range="-1.75 1.75"/>
                <geom name="wrist" class="printed_light" type="box" size="0.006 0.015 0.02" pos="0 0 0.02"/>
                <geom name="m6_case" class="servo" size="0.018 0.0135 0.012" pos="0 0 0.042"/>
                <site name="njf_marker_wrist" pos="0 0.015 0.02" size="0.003"/>

                <body name="link6" pos="0 0 0.045">
                  <joint name="m6" axis="0 1 0" range="-1.75 1.75"/>
                  <geom name="hand" class="printed" type="box" size="0.012 0.006 0.012" pos="0 0 0.012"/>
                  <geom name="tool" class="printed_light" type="capsule" fromto="0 0 0.024 0 0 0.055" size="0.006"/>
                  <site name="njf_marker_hand" pos="0.012 0 0.012" size="0.003"/>
                  <site name="njf_marker_hand_back" pos="0 -0.006 0.014" size="0.003"/>
                  <site name="njf_marker_tip" pos="0 0 0.061" size="0.003"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Safe ranges (radians) are the ctrlranges, chosen by hand as in the paper:
       tighter than the joint limits, so random commands keep the arm above the
       table and in a workspace in front of the cameras (base yaw +-69 degrees). -->
  <actuator>
    <position name="m1" joint="m1" ctrlrange="-1.2 1.2"/>
    <position name="m2" joint="m2" ctrlrange="-0.8 0.8"/>
    <position name="m3" joint="m3" ctrlrange="-1.0 1.0"/>
    <position name="m4" joint="m4" ctrlrange="-1.5 1.5"/>
    <position name="m5" joint="m5" ctrlrange="-1.0 1.0"/>
    <position name="m6" joint="m6" ctrlrange="-1.0 1.0"/>
  </actuator>
</mujoco>
