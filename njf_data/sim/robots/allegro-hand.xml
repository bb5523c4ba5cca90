<!-- A 16-DoF four-finger rigid hand with Allegro-hand proportions: index, middle and
     ring fingers 43.5 mm apart at the end of a 95 x 114 x 36 mm palm, a thumb on
     the index side; 19.6 mm square links (finger: 16.4 base, 54 proximal, 38.4
     medial, 26.7 distal, plus a 12 mm soft pad), four position servos per finger
     (joint 0 spreads the finger about the palm normal, joints 1-3 flex it; the
     thumb's joint 0 swings it into opposition). The servos are position
     controlled with the hand's 0.7 N m peak torque. The palm lies face up on a
     stand, fixed to the world, so every camera of the rig (all look down at 15
     to 65 degrees) sees the palm side and the fingers curl towards the cameras.
     Fingertip markers are the sites njf_marker_fingertip_<finger>: metrics find
     fingertips by that name. Units: metres, radians, kilograms. -->
<mujoco model="allegro-hand">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <custom>
    <!-- Precise servos: no backlash, no jerk. -->
    <numeric name="njf_backlash_deg" data="0"/>
    <numeric name="njf_jerk_deg" data="0"/>
  </custom>

  <default>
    <!-- Links do not collide (the safe ranges keep them apart); the soft pads
         touch the palm, each other and grasped objects. -->
    <geom type="box" contype="0" conaffinity="0" density="1200"/>
    <joint damping="0.03" armature="0.0005"/>
    <position kp="1.2" kv="0.04" forcerange="-0.7 0.7"/>
    <default class="link">
      <geom rgba="0.38 0.38 0.42 1"/>
    </default>
    <default class="link_dark">
      <geom rgba="0.55 0.57 0.62 1"/>
    </default>
    <default class="pad">
      <!-- Silicone: soft contact (long time constant, wide impedance ramp). -->
      <geom type="sphere" rgba="0.92 0.92 0.88 1" contype="2" conaffinity="3" density="1100"
            solref="0.01 1" solimp="0.5 0.95 0.004" friction="1.2 0.02 0.001" condim="4"/>
    </default>
  </default>

  <worldbody>
    <body name="stand">
      <geom name="stand_column" type="cylinder" size="0.02 0.02" pos="-0.02 0 0.02" rgba="0.6 0.62 0.65 1"/>
      <body name="palm" pos="0 0 0.058">
        <geom name="palm_block" size="0.0475 0.057 0.018" pos="0 0 -0.018" rgba="0.3 0.3 0.34 1"
              contype="1" conaffinity="2"/>
        <geom name="palm_cover" size="0.045 0.054 0.002" pos="0 0 0.001" rgba="0.85 0.85 0.82 1"/>
        <site name="njf_marker_palm_centre" pos="0 0 0.003" size="0.002"/>
        <site name="njf_marker_palm_heel" pos="-0.04 0 0.003" size="0.002"/>
        <site name="njf_marker_palm_side" pos="0 -0.054 0.003" size="0.002"/>
      <body name="index_base" pos="0.0475 0.0435 0">
        <joint name="index_j0" axis="0 0 1" range="-0.47 0.47"/>
        <geom name="index_base_link" class="link_dark" size="0.0082 0.0098 0.0098" pos="0.0082 0 0"/>
        <site name="njf_marker_index_base" pos="0.0082 0 0.0098" size="0.002"/>
        <body name="index_proximal" pos="0.0164 0 0">
          <joint name="index_j1" axis="0 -1 0" range="-0.196 1.61"/>
          <geom name="index_proximal_link" class="link" size="0.027 0.0098 0.0098" pos="0.027 0 0"/>
          <site name="njf_marker_index_proximal" pos="0.027 0 0.0098" size="0.002"/>
          <body name="index_medial" pos="0.054 0 0">
            <joint name="index_j2" axis="0 -1 0" range="-0.174 1.709"/>
            <geom name="index_medial_link" class="link_dark" size="0.0192 0.0098 0.0098" pos="0.0192 0 0"/>
            <site name="njf_marker_index_medial" pos="0.0192 0 0.0098" size="0.002"/>
            <body name="index_distal" pos="0.0384 0 0">
              <joint name="index_j3" axis="0 -1 0" range="-0.227 1.618"/>
              <geom name="index_distal_link" class="link" size="0.01335 0.0098 0.0098" pos="0.01335 0 0"/>
              <site name="njf_marker_index_distal" pos="0.01335 0 0.0098" size="0.002"/>
              <geom name="index_pad" class="pad" size="0.012" pos="0.0267 0 0"/>
              <site name="njf_marker_fingertip_index" pos="0.0387 0 0" size="0.002"/>
            </body>
          </body>
        </body>
      </body>
      <body name="middle_base" pos="0.0475 0 0">
        <joint name="middle_j0" axis="0 0 1" range="-0.47 0.47"/>
        <geom name="middle_base_link" class="link_dark" size="0.0082 0.0098 0.0098" pos="0.0082 0 0"/>
        <site name="njf_marker_middle_base" pos="0.0082 0 0.0098" size="0.002"/>
        <body name="middle_proximal" pos="0.0164 0 0">
          <joint name="middle_j1" axis="0 -1 0" range="-0.196 1.61"/>
          <geom name="middle_proximal_link" class="link" size="0.027 0.0098 0.0098" pos="0.027 0 0"/>
          <site name="njf_marker_middle_proximal" pos="0.027 0 0.0098" size="0.002"/>
          <body name="middle_medial" pos="0.054 0 0">
            <joint name="middle_j2" axis="0 -1 0" range="-0.174 1.709"/>
            <geom name="middle_medial_link" class="link_dark" size="0.0192 0.0098 0.0098" pos="0.0192 0 0"/>
            <site name="njf_marker_middle_medial" pos="0.0192 0 0.0098" size="0.002"/>
            <body name="middle_distal" pos="0.0384 0 0">
              <joint name="middle_j3" axis="0 -1 0" range="-0.227 1.618"/>
              <geom name="middle_distal_link" class="link" size="0.01335 0.0098 0.0098" pos="0.01335 0 0"/>
              <site name="njf_marker_middle_distal" pos="0.01335 0 0.0098" size="0.002"/>
              <geom name="middle_pad" class="pad" size="0.012" pos="0.0267 0 0"/>
              <site name="njf_marker_fingertip_middle" pos="0.0387 0 0" size="0.002"/>
            </body>
          </body>
        </body>
      </body>
      <body name="ring_base" pos="0.0475 -0.0435 0">
        <joint name="ring_j0" axis="0 0 1" range="-0.47 0.47"/>
        <geom name="ring_base_link" class="link_dark" size="0.0082 0.0098 0.0098" pos="0.0082 0 0"/>
        <site name="njf_marker_ring_base" pos="0.0082 0 0.0098" size="0.002"/>
        <body name="ring_proximal" pos="0.0164 0 0">
          <joint name="ring_j1" axis="0 -1 0" range="-0.196 1.61"/>
          <geom name="ring_proximal_link" class="link" size="0.027 0.0098 0.0098" pos="0.027 0 0"/>
          <site name="njf_marker_ring_proximal" pos="0.027 0 0.0098" size="0.002"/>
          <body name="ring_medial" pos="0.054 0 0">
            <joint name="ring_j2" axis="0 -1 0" range="-0.174 1.709"/>
            <geom name="ring_medial_link" class="link_dark" size="0.0192 0.0098 0.0098" pos="0.0192 0 0"/>
            <site name="njf_marker_ring_medial" pos="0.0192 0 0.0098" size="0.002"/>
            <body name="ring_distal" pos="0.0384 0 0">
              <joint name="ring_j3" axis="0 -1 0" range="-0.227 1.618"/>
              <geom name="ring_distal_link" class="link" size="0.01335 0.0098 0.0098" pos="0.01335 0 0"/>
              <site name="njf_marker_ring_distal" pos="0.01335 0 0.0098" size="0.002"/>
              <geom name="ring_pad" class="pad" size="0.012" pos="0.0267 0 0"/>
              <site name="njf_marker_fingertip_ring" pos="0.0387 0 0" size="0.002"/>
            </body>
          </body>
        </body>
      </body>
      <body name="thumb_base" pos="-0.012 0.057 -0.004">
        <joint name="thumb_j0" axis="1 0 0" range="0.263 1.396"/>
        <geom name="thumb_base_link" class="link_dark" size="0.0098 0.00885 0.0098" pos="0 0.00885 0"/>
        <site name="njf_marker_thumb_base" pos="0 0.00885 0.0098" size="0.002"/>
        <body name="thumb_proximal" pos="0 0.0177 0">
          <joint name="thumb_j1" axis="0 0 1" range="-0.105 1.163"/>
          <geom name="thumb_proximal_link" class="link" size="0.0098 0.019 0.0098" pos="0 0.019 0"/>
          <site name="njf_marker_thumb_proximal" pos="0 0.019 0.0098" size="0.002"/>
          <body name="thumb_medial" pos="0 0.038 0">
            <joint name="thumb_j2" axis="-1 0 0" range="-0.189 1.644"/>
            <geom name="thumb_medial_link" class="link_dark" size="0.0098 0.0257 0.0098" pos="0 0.0257 0"/>
            <site name="njf_marker_thumb_medial" pos="0 0.0257 0.0098" size="0.002"/>
            <body name="thumb_distal" pos="0 0.0514 0">
              <joint name="thumb_j3" axis="-1 0 0" range="-0.162 1.719"/>
              <geom name="thumb_distal_link" class="link" size="0.0098 0.02115 0.0098" pos="0 0.02115 0"/>
              <site name="njf_marker_thumb_distal" pos="0 0.02115 0.0098" size="0.002"/>
              <geom name="thumb_pad" class="pad" size="0.012" pos="0 0.0423 0"/>
              <site name="njf_marker_fingertip_thumb" pos="0 0.0543 0" size="0.002"/>
            </body>
          </body>
        </body>
      </body>
      </body>
    </body>
  </worldbody>

  <!-- Safe ranges (radians) are the ctrlranges: a little inside the joint
       limits; the middle of each range is the rest pose (a relaxed, half-open hand). -->
  <actuator>
    <position name="index_j0" joint="index_j0" ctrlrange="-0.4 0.4"/>
    <position name="index_j1" joint="index_j1" ctrlrange="-0.1 1.5"/>
    <position name="index_j2" joint="index_j2" ctrlrange="-0.1 1.6"/>
    <position name="index_j3" joint="index_j3" ctrlrange="-0.1 1.5"/>
    <position name="middle_j0" joint="middle_j0" ctrlrange="-0.4 0.4"/>
    <position name="middle_j1" joint="middle_j1" ctrlrange="-0.1 1.5"/>
    <position name="middle_j2" joint="middle_j2" ctrlrange="-0.1 1.6"/>
    <position name="middle_j3" joint="middle_j3" ctrlrange="-0.1 1.5"/>
    <position name="ring_j0" joint="ring_j0" ctrlrange="-0.4 0.4"/>
    <position name="ring_j1" joint="ring_j1" ctrlrange="-0.1 1.5"/>
    <position name="ring_j2" joint="ring_j2" ctrlrange="-0.1 1.6"/>
    <position name="ring_j3" joint="ring_j3" ctrlrange="-0.1 1.5"/>
    <position name="thumb_j0" joint="thumb_j0" ctrlrange="0.3 1.35"/>
    <position name="thumb_j1" joint="thumb_j1" ctrlrange="-0.05 1.1"/>
    <position name="thumb_j2" joint="thumb_j2" ctrlrange="-0.1 1.5"/>
    <position name="thumb_j3" joint="thumb_j3" ctrlrange="-0.1 1.6"/>
  </actuator>
</mujoco>

