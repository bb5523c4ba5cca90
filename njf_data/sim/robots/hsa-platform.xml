<!-- A compliant wrist-like parallel platform after the paper's HSA platform: four
     handed-shearing-auxetic actuators (26 mm tubes, 44 mm apart in a 2x2 square)
     joined at the top by a rigid plate, each twisted at its bottom by a
     Dynamixel MX-28-like position servo. Diagonal actuators share a handedness
     (ne, sw right-handed; nw, se left-handed); each servo axis points along its
     handedness, so a positive command extends every actuator.

     How an actuator is modelled, bottom to top:
       servo (hinge, commanded)  -> the tube's lower half, which can bend (two
       spring hinges) -> the upper half, which telescopes: `extend` (slide) is
       held to 8 mm per radian of servo rotation by a joint equality (the
       auxetic's twist-extension coupling), `give` (slide spring, 2000 N/m) is
       the tube's axial compliance and `twist_give` (hinge spring) its torsional
       compliance -> a point connection to the plate, 12 mm out from the tube's
       axis, so a tube's twist pushes the plate round its vertical axis.
     All four servos forward: the plate rises (the twists of the two
     handednesses cancel). Left pair vs right pair: roll; front vs back: pitch;
     one diagonal against the other: yaw (the twists add). So 4 servos give 3
     rotations and 1 translation, all through the compliance, and an external
     load (the payload option) deforms the platform.

     Options: `payload` attaches hsa-platform.payload.xml at the plate's
     payload_mount site: a 14 cm rod with a 343 g weight at its end (350 g in
     all) that tilts the plate at rest. Units: metres, radians, kilograms. -->
<mujoco model="hsa-platform">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <numeric name="njf_backlash_deg" data="0"/>
    <numeric name="njf_jerk_deg" data="0"/>
    <text name="njf_option_payload" data="hsa-platform.payload.xml"/>
  </custom>

  <default>
    <!-- No contacts: the tubes never touch inside the safe range, and the
         platform's deformation comes from its joints' springs. -->
    <geom contype="0" conaffinity="0" density="1100"/>
    <joint damping="0.02" armature="0.0002"/>
    <position kp="4" kv="0.08" forcerange="-2.5 2.5"/>
    <!-- Couplings and the plate's connections are meant rigid: MuJoCo's soft
         constraints are as stiff as the light parts they join allow only with
         the a short time constant (4 timesteps) and an impedance near 1. -->
    <equality solref="0.008 1" solimp="0.99 0.995 0.001"/>
    <default class="servo">
      <geom type="box" rgba="0.15 0.15 0.17 1"/>
      <joint range="-1.6 1.6" damping="0.05" armature="0.002"/>
    </default>
    <default class="bend">
      <joint stiffness="6" damping="0.2" range="-0.35 0.35"/>
    </default>
    <default class="give">
      <joint stiffness="2000" damping="25" range="-0.02 0.02"/>
    </default>
    <default class="twist_give">
      <joint stiffness="0.25" damping="0.03" range="-1.2 1.2"/>
    </default>
    <default class="hsa_right">
      <!-- FPU 50 elastomer prints, lighter than solid: a lattice. -->
      <geom type="cylinder" density="350" rgba="0.35 0.55 0.85 1"/>
    </default>
    <default class="hsa_left">
      <geom type="cylinder" density="350" rgba="0.9 0.5 0.25 1"/>
    </default>
  </default>

  <worldbody>
    <body name="base">
      <geom name="base_plate" type="box" size="0.055 0.055 0.003" pos="0 0 0.003" rgba="0.85 0.85 0.8 1"/>
      <site name="njf_marker_base_corner" pos="0.05 -0.05 0.006" size="0.002"/>
      <geom name="ne_servo_case" class="servo" size="0.016 0.016 0.015" pos="0.022 0.022 0.021"/>
      <body name="ne_horn" pos="0.022 0.022 0.036">
        <joint name="ne_servo" axis="0 0 1" class="servo"/>
        <geom name="ne_horn_disc" type="cylinder" size="0.012 0.002" pos="0 0 0.002" rgba="0.8 0.8 0.82 1"/>
        <body name="ne_lower" pos="0 0 0.004">
          <joint name="ne_bend_x" axis="1 0 0" class="bend"/>
          <joint name="ne_bend_y" axis="0 1 0" class="bend"/>
          <geom name="ne_lower_tube" class="hsa_right" fromto="0 0 0 0 0 0.05" size="0.013"/>
          <site name="njf_marker_ne_lower" pos="0.0092 0.0092 0.03" size="0.002"/>
          <body name="ne_upper" pos="0 0 0.035">
            <joint name="ne_extend" type="slide" axis="0 0 1" range="-0.02 0.02" armature="0.05"/>
            <joint name="ne_give" type="slide" axis="0 0 1" class="give"/>
            <joint name="ne_twist_give" axis="0 0 1" class="twist_give"/>
            <geom name="ne_upper_tube" class="hsa_right" fromto="0 0 0 0 0 0.05" size="0.0122"/>
            <site name="njf_marker_ne_upper" pos="0.0086 0.0086 0.035" size="0.002"/>
          </body>
        </body>
      </body>
      <geom name="nw_servo_case" class="servo" size="0.016 0.016 0.015" pos="-0.022 0.022 0.021"/>
      <body name="nw_horn" pos="-0.022 0.022 0.036">
        <joint name="nw_servo" axis="0 0 -1" class="servo"/>
        <geom name="nw_horn_disc" type="cylinder" size="0.012 0.002" pos="0 0 0.002" rgba="0.8 0.8 0.82 1"/>
        <body name="nw_lower" pos="0 0 0.004">
          <joint name="nw_bend_x" axis="1 0 0" class="bend"/>
          <joint name="nw_bend_y" axis="0 1 0" class="bend"/>
          <geom name="nw_lower_tube" class="hsa_left" fromto="0 0 0 0 0 0.05" size="0.013"/>
          <site name="njf_marker_nw_lower" pos="-0.0092 0.0092 0.03" size="0.002"/>
          <body name="nw_upper" pos="0 0 0.035">
            <joint name="nw_extend" type="slide" axis="0 0 1" range="-0.02 0.02" armature="0.05"/>
            <joint name="nw_give" type="slide" axis="0 0 1" class="give"/>
            <joint name="nw_twist_give" axis="0 0 1" class="twist_give"/>
            <geom name="nw_upper_tube" class="hsa_left" fromto="0 0 0 0 0 0.05" size="0.0122"/>
            <site name="njf_marker_nw_upper" pos="-0.0086 0.0086 0.035" size="0.002"/>
          </body>
        </body>
      </body>
      <geom name="sw_servo_case" class="servo" size="0.016 0.016 0.015" pos="-0.022 -0.022 0.021"/>
      <body name="sw_horn" pos="-0.022 -0.022 0.036">
        <joint name="sw_servo" axis="0 0 1" class="servo"/>
        <geom name="sw_horn_disc" type="cylinder" size="0.012 0.002" pos="0 0 0.002" rgba="0.8 0.8 0.82 1"/>
        <body name="sw_lower" pos="0 0 0.004">
          <joint name="sw_bend_x" axis="1 0 0" class="bend"/>
          <joint name="sw_bend_y" axis="0 1 0" class="bend"/>
          <geom name="sw_lower_tube" class="hsa_right" fromto="0 0 0 0 0 0.05" size="0.013"/>
          <site name="njf_marker_sw_lower" pos="-0.0092 -0.0092 0.03" size="0.002"/>
          <body name="sw_upper" pos="0 0 0.035">
            <joint name="sw_extend" type="slide" axis="0 0 1" range="-0.02 0.02" armature="0.05"/>
            <joint name="sw_give" type="slide" axis="0 0 1" class="give"/>
            <joint name="sw_twist_give" axis="0 0 1" class="twist_give"/>
            <geom name="sw_upper_tube" class="hsa_right" fromto="0 0 0 0 0 0.05" size="0.0122"/>
            <site name="njf_marker_sw_upper" pos="-0.0086 -0.0086 0.035" size="0.002"/>
          </body>
        </body>
      </body>
      <geom name="se_servo_case" class="servo" size="0.016 0.016 0.015" pos="0.022 -0.022 0.021"/>
      <body name="se_horn" pos="0.022 -0.022 0.036">
        <joint name="se_servo" axis="0 0 -1" class="servo"/>
        <geom name="se_horn_disc" type="cylinder" size="0.012 0.002" pos="0 0 0.002" rgba="0.8 0.8 0.82 1"/>
        <body name="se_lower" pos="0 0 0.004">
          <joint name="se_bend_x" axis="1 0 0" class="bend"/>
          <joint name="se_bend_y" axis="0 1 0" class="bend"/>
          <geom name="se_lower_tube" class="hsa_left" fromto="0 0 0 0 0 0.05" size="0.013"/>
          <site name="njf_marker_se_lower" pos="0.0092 -0.0092 0.03" size="0.002"/>
          <body name="se_upper" pos="0 0 0.035">
            <joint name="se_extend" type="slide" axis="0 0 1" range="-0.02 0.02" armature="0.05"/>
            <joint name="se_give" type="slide" axis="0 0 1" class="give"/>
            <joint name="se_twist_give" axis="0 0 1" class="twist_give"/>
            <geom name="se_upper_tube" class="hsa_left" fromto="0 0 0 0 0 0.05" size="0.0122"/>
            <site name="njf_marker_se_upper" pos="0.0086 -0.0086 0.035" size="0.002"/>
          </body>
        </body>
      </body>
    </body>
    <body name="top_plate" pos="0 0 0.125">
      <freejoint name="top_plate_free"/>
      <geom name="top_plate_slab" type="box" size="0.045 0.045 0.004" pos="0 0 0.004" density="1200"
            rgba="0.92 0.92 0.88 1"/>
      <geom name="top_plate_knob" type="cylinder" size="0.012 0.004" pos="0.02 0.02 0.012" rgba="0.3 0.6 0.4 1"/>
      <site name="payload_mount" pos="0 0 0.008" size="0.002"/>
      <site name="njf_marker_plate_centre" pos="0 0 0.008" size="0.002"/>
      <site name="njf_marker_plate_ne" pos="0.04 0.04 0.008" size="0.002"/>
      <site name="njf_marker_plate_nw" pos="-0.04 0.04 0.008" size="0.002"/>
      <site name="njf_marker_plate_sw" pos="-0.04 -0.04 0.008" size="0.002"/>
      <site name="njf_marker_plate_se" pos="0.04 -0.04 0.008" size="0.002"/>
      <site name="njf_marker_plate_edge_e" pos="0.045 0 0.004" size="0.002"/>
      <site name="njf_marker_plate_edge_s" pos="0 -0.045 0.004" size="0.002"/>
      <site name="njf_marker_tip" pos="0.02 0.02 0.016" size="0.002"/>
    </body>
  </worldbody>

  <equality>
    <joint name="ne_extension" joint1="ne_extend" joint2="ne_servo" polycoef="0 0.008 0 0 0"/>
    <connect name="ne_top" body1="top_plate" body2="ne_upper" anchor="0.0305 0.0305 0"/>
    <joint name="nw_extension" joint1="nw_extend" joint2="nw_servo" polycoef="0 0.008 0 0 0"/>
    <connect name="nw_top" body1="top_plate" body2="nw_upper" anchor="-0.0305 0.0305 0"/>
    <joint name="sw_extension" joint1="sw_extend" joint2="sw_servo" polycoef="0 0.008 0 0 0"/>
    <connect name="sw_top" body1="top_plate" body2="sw_upper" anchor="-0.0305 -0.0305 0"/>
    <joint name="se_extension" joint1="se_extend" joint2="se_servo" polycoef="0 0.008 0 0 0"/>
    <connect name="se_top" body1="top_plate" body2="se_upper" anchor="0.0305 -0.0305 0"/>
  </equality>

  <!-- Safe ranges (radians of servo rotation, +-86 degrees): +-12 mm of extension per actuator. -->
  <actuator>
    <position name="ne_servo" joint="ne_servo" ctrlrange="-1.5 1.5"/>
    <position name="nw_servo" joint="nw_servo" ctrlrange="-1.5 1.5"/>
    <position name="sw_servo" joint="sw_servo" ctrlrange="-1.5 1.5"/>
    <position name="se_servo" joint="se_servo" ctrlrange="-1.5 1.5"/>
  </actuator>
</mujoco>

