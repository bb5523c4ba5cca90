<!-- A tiny planar finger: two hinge links moving in the x-z plane, driven by
     position servos. It is the CI robot: a handful of geoms, fast to simulate
     and to render at 64x48. Units: metres, radians, kilograms. -->
<mujoco model="finger">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <!-- The CI robot is clean: no backlash and no jerk. -->
    <numeric name="njf_backlash_deg" data="0"/>
    <numeric name="njf_jerk_deg" data="0"/>
  </custom>

  <default>
    <!-- No contacts: the finger never touches the table inside its safe range,
         and contact-free settling is deterministic and fast. -->
    <geom contype="0" conaffinity="0" density="1000"/>
    <joint damping="0.002" armature="0.0005"/>
    <position kp="0.6" kv="0.02" forcerange="-0.5 0.5"/>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0">
      <geom name="base_block" type="box" size="0.02 0.02 0.012" pos="0 0 0.012" rgba="0.25 0.35 0.6 1"/>
      <geom name="knuckle_housing" type="cylinder" size="0.012 0.014" pos="0 0 0.03"
            quat="0.7071068 0.7071068 0 0" rgba="0.3 0.3 0.35 1"/>
      <body name="proximal" pos="0 0 0.03">
        <joint name="knuckle" type="hinge" axis="0 1 0" range="-1.2 1.2"/>
        <geom name="proximal_link" type="capsule" fromto="0 0 0 0 0 0.05" size="0.008"
              rgba="0.9 0.55 0.2 1"/>
        <body name="distal" pos="0 0 0.05">
          <joint name="middle" type="hinge" axis="0 1 0" range="0 1.6"/>
          <geom name="distal_link" type="capsule" fromto="0 0 0 0 0 0.04" size="0.007"
                rgba="0.85 0.85 0.8 1"/>
          <site name="njf_marker_tip" pos="0 0 0.047" size="0.002"/>
          <site name="njf_marker_distal_mid" pos="0.007 0 0.02" size="0.002"/>
        </body>
        <site name="njf_marker_proximal_mid" pos="0.008 0 0.025" size="0.002"/>
        <site name="njf_marker_proximal_end" pos="0 0 0.05" size="0.002"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="knuckle" joint="knuckle" ctrlrange="-1.0 1.0"/>
    <position name="middle" joint="middle" ctrlrange="0.1 1.4"/>
  </actuator>
</mujoco>
