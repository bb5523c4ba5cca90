<!-- A soft-rigid pneumatic hand after the paper's 3D-printed hand (PneuNet
     fingers on a rigid palm core in an elastomer skin), standing upright on a
     stand. 15 pressure channels: three chambers (base, mid, tip) in each of five
     fingers. A chamber is a chain of four short hinge segments with springs (the
     elastomer) whose angles a joint equality keeps alike, so a finger bends as a
     continuous curve, and gives where it touches something; each channel
     commands its chamber's first segment (pressure -> curvature, a little
     softened by the springs it works against). Palm 84 x 30 x 90 mm; fingers 62
     to 82 mm long, 16-19 mm thick, 12 segments each, bending towards the palm's
     front (-y). Markers at the end of every chamber; fingertip markers are
     njf_marker_fingertip_<finger>. The same hand on a 2-DoF arm (17 channels) is
     pneumatic-hand-arm.xml. Units: metres, radians, kilograms.
     The palm and fingers are in pneumatic-hand.parts.xml, the channels in
     pneumatic-hand.drive.xml, so the two robots share them. -->
<mujoco model="pneumatic-hand">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <custom>
    <numeric name="njf_backlash_deg" data="0"/>
    <numeric name="njf_jerk_deg" data="0"/>
  </custom>
  <include file="pneumatic-hand.drive.xml"/>
  <worldbody>
    <body name="stand">
      <geom name="stand_foot" type="box" size="0.05 0.035 0.006" pos="0 0 0.006" rgba="0.6 0.62 0.65 1"/>
      <geom name="stand_post" type="box" size="0.03 0.01 0.022" pos="0 0 0.034" rgba="0.5 0.52 0.55 1"/>
      <body name="palm" pos="0 0 0.056">
        <include file="pneumatic-hand.parts.xml"/>
      </body>
    </body>
  </worldbody>
</mujoco>
