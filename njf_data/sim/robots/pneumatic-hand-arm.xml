<!-- The pneumatic hand (pneumatic-hand.xml) hanging from the tool flange of a
     2-DoF arm, as in the paper's UR5 experiments where only the two shoulder
     joints move the hand horizontally (shoulder_pan) and vertically
     (shoulder_lift). The arm is a compact stand-in for the UR5 (0.26 m column,
     0.18 m upper arm), so the hand stays large in the rig's images; its servos
     are stiff industrial position servos. 17 channels: the arm's two, then the
     hand's 15. A separate robot file rather than an option because the arm is
     the hand's parent in the kinematic tree, which an attached fragment cannot
     express. Units: metres, radians, kilograms. -->
<mujoco model="pneumatic-hand-arm">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <custom>
    <numeric name="njf_backlash_deg" data="0"/>
    <numeric name="njf_jerk_deg" data="0"/>
  </custom>
  <default>
    <default class="arm">
      <geom type="capsule" rgba="0.65 0.72 0.8 1" density="800" contype="0" conaffinity="0"/>
      <joint damping="2" armature="0.05"/>
    </default>
  </default>
  <!-- The arm's safe ranges keep the fingertips above the table. -->
  <actuator>
    <position name="shoulder_pan" joint="shoulder_pan" kp="200" kv="20" forcerange="-60 60" ctrlrange="-0.3 0.3"/>
    <position name="shoulder_lift" joint="shoulder_lift" kp="200" kv="20" forcerange="-60 60" ctrlrange="-0.2 0.2"/>
  </actuator>
  <include file="pneumatic-hand.drive.xml"/>
  <worldbody>
    <body name="arm_base">
      <geom name="arm_foot" class="arm" type="cylinder" size="0.05 0.008" pos="0 0 0.008" rgba="0.3 0.32 0.36 1"/>
      <geom name="arm_column" class="arm" fromto="0 0 0.01 0 0 0.23" size="0.03"/>
      <body name="shoulder" pos="0 0 0.26">
        <joint name="shoulder_pan" class="arm" axis="0 0 1" range="-0.6 0.6"/>
        <geom name="shoulder_housing" class="arm" type="cylinder" size="0.034 0.03" rgba="0.3 0.32 0.36 1"/>
        <body name="upper_arm">
          <joint name="shoulder_lift" class="arm" axis="0 -1 0" range="-0.5 0.5"/>
          <geom name="upper_arm_tube" class="arm" fromto="0 0 0 0.18 0 0" size="0.025"/>
          <site name="njf_marker_upper_arm" pos="0.1 0 0.025" size="0.002"/>
          <body name="flange" pos="0.18 0 -0.03">
            <geom name="wrist" class="arm" fromto="0 0 0.03 0 0 -0.01" size="0.024" rgba="0.3 0.32 0.36 1"/>
            <site name="njf_marker_wrist" pos="0.024 0 0.01" size="0.002"/>
            <!-- The hand upside down: fingers point at the table, palm front to +y. -->
            <body name="palm" pos="0 0 -0.012" quat="0 1 0 0">
              <include file="pneumatic-hand.parts.xml"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
