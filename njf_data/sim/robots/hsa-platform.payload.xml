<!-- The payload option of hsa-platform (see hsa-platform.xml): a wooden rod glued
     to the top plate, 14 cm long, with calibration weights of 343 g at its end,
     350 g in all, as in the paper's changed-dynamics experiment. Attached at the
     robot's site named by njf_attach_site; its names get the prefix "payload_". -->
<mujoco model="hsa-platform-payload">
  <compiler angle="radian"/>
  <custom>
    <text name="njf_attach_site" data="payload_mount"/>
  </custom>
  <worldbody>
    <body name="rod">
      <geom name="rod" type="capsule" fromto="0 0 0.005 0.14 0 0.005" size="0.005" mass="0.007"
            contype="0" conaffinity="0" rgba="0.75 0.6 0.4 1"/>
      <geom name="weight" type="cylinder" size="0.016 0.021" pos="0.13 0 0.031" mass="0.343"
            contype="0" conaffinity="0" rgba="0.7 0.7 0.72 1"/>
    </body>
  </worldbody>
</mujoco>
