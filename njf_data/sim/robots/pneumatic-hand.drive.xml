<!-- Part of the bundled pneumatic hand, included by pneumatic-hand.xml and
     pneumatic-hand-arm.xml (a file with a dot in its name is not a robot). Materials, the chambers' couplings and the 15 pressure channels.
     Written once by a small script from the numbers in pneumatic-hand.xml's
     comment; edit it by hand. -->
<mujoco>
  <default>
    <!-- Soft fingers grasp: their shells touch scene objects (contact group 2)
         but not each other, the palm or the table. -->
    <geom contype="0" conaffinity="0" density="1100"/>
    <default class="core">
      <geom rgba="0.3 0.32 0.36 1" density="1300"/>
    </default>
    <default class="skin">
      <geom rgba="0.85 0.82 0.75 1" contype="2"/>
    </default>
    <default class="chamber">
      <!-- Elastomer (Agilus-like), soft contact. -->
      <geom type="capsule" rgba="0.95 0.6 0.3 1" contype="2" density="1150"
            solref="0.01 1" solimp="0.5 0.95 0.004" friction="1.2 0.02 0.001" condim="4"/>
    </default>
    <default class="chamber_light">
      <geom type="capsule" rgba="0.97 0.8 0.55 1" contype="2" density="1150"
            solref="0.01 1" solimp="0.5 0.95 0.004" friction="1.2 0.02 0.001" condim="4"/>
    </default>
    <default class="segment">
      <!-- The elastomer's bending stiffness and the chamber's air damping. -->
      <joint axis="1 0 0" stiffness="0.05" damping="0.003" armature="2e-5" range="-0.3 0.45"/>
    </default>
    <!-- A chamber bends its four segments alike; stiff but soft enough to give
         where a finger touches something. -->
    <equality solref="0.008 1" solimp="0.95 0.99 0.001"/>
    <!-- Pressure to curvature: each channel's servo sets its chamber's first
         segment; the couplings carry it along the chamber. -->
    <position kp="1.5" kv="0.01" forcerange="-0.6 0.6"/>
  </default>
  <equality>
    <joint name="index_base1_coupling" joint1="index_base1" joint2="index_base0"/>
    <joint name="index_base2_coupling" joint1="index_base2" joint2="index_base0"/>
    <joint name="index_base3_coupling" joint1="index_base3" joint2="index_base0"/>
    <joint name="index_mid1_coupling" joint1="index_mid1" joint2="index_mid0"/>
    <joint name="index_mid2_coupling" joint1="index_mid2" joint2="index_mid0"/>
    <joint name="index_mid3_coupling" joint1="index_mid3" joint2="index_mid0"/>
    <joint name="index_tip1_coupling" joint1="index_tip1" joint2="index_tip0"/>
    <joint name="index_tip2_coupling" joint1="index_tip2" joint2="index_tip0"/>
    <joint name="index_tip3_coupling" joint1="index_tip3" joint2="index_tip0"/>
    <joint name="middle_base1_coupling" joint1="middle_base1" joint2="middle_base0"/>
    <joint name="middle_base2_coupling" joint1="middle_base2" joint2="middle_base0"/>
    <joint name="middle_base3_coupling" joint1="middle_base3" joint2="middle_base0"/>
    <joint name="middle_mid1_coupling" joint1="middle_mid1" joint2="middle_mid0"/>
    <joint name="middle_mid2_coupling" joint1="middle_mid2" joint2="middle_mid0"/>
    <joint name="middle_mid3_coupling" joint1="middle_mid3" joint2="middle_mid0"/>
    <joint name="middle_tip1_coupling" joint1="middle_tip1" joint2="middle_tip0"/>
    <joint name="middle_tip2_coupling" joint1="middle_tip2" joint2="middle_tip0"/>
    <joint name="middle_tip3_coupling" joint1="middle_tip3" joint2="middle_tip0"/>
    <joint name="ring_base1_coupling" joint1="ring_base1" joint2="ring_base0"/>
    <joint name="ring_base2_coupling" joint1="ring_base2" joint2="ring_base0"/>
    <joint name="ring_base3_coupling" joint1="ring_base3" joint2="ring_base0"/>
    <joint name="ring_mid1_coupling" joint1="ring_mid1" joint2="ring_mid0"/>
    <joint name="ring_mid2_coupling" joint1="ring_mid2" joint2="ring_mid0"/>
    <joint name="ring_mid3_coupling" joint1="ring_mid3" joint2="ring_mid0"/>
    <joint name="ring_tip1_coupling" joint1="ring_tip1" joint2="ring_tip0"/>
    <joint name="ring_tip2_coupling" joint1="ring_tip2" joint2="ring_tip0"/>
    <joint name="ring_tip3_coupling" joint1="ring_tip3" joint2="ring_tip0"/>
    <joint name="little_base1_coupling" joint1="little_base1" joint2="little_base0"/>
    <joint name="little_base2_coupling" joint1="little_base2" joint2="little_base0"/>
    <joint name="little_base3_coupling" joint1="little_base3" joint2="little_base0"/>
    <joint name="little_mid1_coupling" joint1="little_mid1" joint2="little_mid0"/>
    <joint name="little_mid2_coupling" joint1="little_mid2" joint2="little_mid0"/>
    <joint name="little_mid3_coupling" joint1="little_mid3" joint2="little_mid0"/>
    <joint name="little_tip1_coupling" joint1="little_tip1" joint2="little_tip0"/>
    <joint name="little_tip2_coupling" joint1="little_tip2" joint2="little_tip0"/>
    <joint name="little_tip3_coupling" joint1="little_tip3" joint2="little_tip0"/>
    <joint name="thumb_base1_coupling" joint1="thumb_base1" joint2="thumb_base0"/>
    <joint name="thumb_base2_coupling" joint1="thumb_base2" joint2="thumb_base0"/>
    <joint name="thumb_base3_coupling" joint1="thumb_base3" joint2="thumb_base0"/>
    <joint name="thumb_mid1_coupling" joint1="thumb_mid1" joint2="thumb_mid0"/>
    <joint name="thumb_mid2_coupling" joint1="thumb_mid2" joint2="thumb_mid0"/>
    <joint name="thumb_mid3_coupling" joint1="thumb_mid3" joint2="thumb_mid0"/>
    <joint name="thumb_tip1_coupling" joint1="thumb_tip1" joint2="thumb_tip0"/>
    <joint name="thumb_tip2_coupling" joint1="thumb_tip2" joint2="thumb_tip0"/>
    <joint name="thumb_tip3_coupling" joint1="thumb_tip3" joint2="thumb_tip0"/>
  </equality>
  <!-- Safe ranges, radians per segment (times 4 per chamber): a little back
       bend (vacuum) to 69 degrees of bend per chamber; the middle is the rest pose. -->
  <actuator>
    <position name="index_base" joint="index_base0" ctrlrange="-0.05 0.3"/>
    <position name="index_mid" joint="index_mid0" ctrlrange="-0.05 0.3"/>
    <position name="index_tip" joint="index_tip0" ctrlrange="-0.05 0.3"/>
    <position name="middle_base" joint="middle_base0" ctrlrange="-0.05 0.3"/>
    <position name="middle_mid" joint="middle_mid0" ctrlrange="-0.05 0.3"/>
    <position name="middle_tip" joint="middle_tip0" ctrlrange="-0.05 0.3"/>
    <position name="ring_base" joint="ring_base0" ctrlrange="-0.05 0.3"/>
    <position name="ring_mid" joint="ring_mid0" ctrlrange="-0.05 0.3"/>
    <position name="ring_tip" joint="ring_tip0" ctrlrange="-0.05 0.3"/>
    <position name="little_base" joint="little_base0" ctrlrange="-0.05 0.3"/>
    <position name="little_mid" joint="little_mid0" ctrlrange="-0.05 0.3"/>
    <position name="little_tip" joint="little_tip0" ctrlrange="-0.05 0.3"/>
    <position name="thumb_base" joint="thumb_base0" ctrlrange="-0.05 0.3"/>
    <position name="thumb_mid" joint="thumb_mid0" ctrlrange="-0.05 0.3"/>
    <position name="thumb_tip" joint="thumb_tip0" ctrlrange="-0.05 0.3"/>
  </actuator>
</mujoco>
