<!-- Part of the bundled pneumatic hand, included by pneumatic-hand.xml and
     pneumatic-hand-arm.xml (a file with a dot in its name is not a robot). The palm and five fingers, in the palm's frame (fingers along +z, palm front -y).
     Written once by a small script from the numbers in pneumatic-hand.xml's
     comment; edit it by hand. -->
<mujoco>
  <geom name="palm_core" type="box" size="0.04 0.012 0.045" pos="0 0 0.045" class="core"/>
  <geom name="palm_skin_front" type="box" size="0.042 0.003 0.043" pos="0 -0.0135 0.045" class="skin"/>
  <geom name="palm_skin_back" type="box" size="0.042 0.003 0.043" pos="0 0.0135 0.045" class="skin"/>
  <site name="njf_marker_palm_front" pos="0 -0.0165 0.06" size="0.002"/>
  <site name="njf_marker_palm_back" pos="0 0.0165 0.06" size="0.002"/>
  <site name="njf_marker_palm_side" pos="-0.042 0 0.05" size="0.002"/>
  <body name="index_root" pos="-0.03 0 0.09" quat="1 0 0 0">
    <geom name="index_socket" type="cylinder" size="0.0094 0.004" pos="0 0 0.002" class="skin"/>
    <body name="index_base0" pos="0 0 0.0040">
      <joint name="index_base0" class="segment"/>
      <geom name="index_base0_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0085"/>
      <body name="index_base1" pos="0 0 0.0062">
        <joint name="index_base1" class="segment"/>
        <geom name="index_base1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0083"/>
        <body name="index_base2" pos="0 0 0.0062">
          <joint name="index_base2" class="segment"/>
          <geom name="index_base2_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0081"/>
          <body name="index_base3" pos="0 0 0.0062">
            <joint name="index_base3" class="segment"/>
            <geom name="index_base3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0080"/>
            <site name="njf_marker_index_base" pos="0 0.0080 0.0062" size="0.002"/>
            <body name="index_mid0" pos="0 0 0.0062">
              <joint name="index_mid0" class="segment"/>
              <geom name="index_mid0_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0078"/>
              <body name="index_mid1" pos="0 0 0.0062">
                <joint name="index_mid1" class="segment"/>
                <geom name="index_mid1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0076"/>
                <body name="index_mid2" pos="0 0 0.0062">
                  <joint name="index_mid2" class="segment"/>
                  <geom name="index_mid2_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0074"/>
                  <body name="index_mid3" pos="0 0 0.0062">
                    <joint name="index_mid3" class="segment"/>
                    <geom name="index_mid3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0073"/>
                    <site name="njf_marker_index_mid" pos="0 0.0073 0.0062" size="0.002"/>
                    <body name="index_tip0" pos="0 0 0.0062">
                      <joint name="index_tip0" class="segment"/>
                      <geom name="index_tip0_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0071"/>
                      <body name="index_tip1" pos="0 0 0.0062">
                        <joint name="index_tip1" class="segment"/>
                        <geom name="index_tip1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0069"/>
                        <body name="index_tip2" pos="0 0 0.0062">
                          <joint name="index_tip2" class="segment"/>
                          <geom name="index_tip2_shell" class="chamber" fromto="0 0 0 0 0 0.0062" size="0.0067"/>
                          <body name="index_tip3" pos="0 0 0.0062">
                            <joint name="index_tip3" class="segment"/>
                            <geom name="index_tip3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0062" size="0.0066"/>
                            <site name="njf_marker_fingertip_index" pos="0 0 0.0128" size="0.002"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
  <body name="middle_root" pos="-0.01 0 0.09" quat="1 0 0 0">
    <geom name="middle_socket" type="cylinder" size="0.0097 0.004" pos="0 0 0.002" class="skin"/>
    <body name="middle_base0" pos="0 0 0.0040">
      <joint name="middle_base0" class="segment"/>
      <geom name="middle_base0_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0088"/>
      <body name="middle_base1" pos="0 0 0.0068">
        <joint name="middle_base1" class="segment"/>
        <geom name="middle_base1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0086"/>
        <body name="middle_base2" pos="0 0 0.0068">
          <joint name="middle_base2" class="segment"/>
          <geom name="middle_base2_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0084"/>
          <body name="middle_base3" pos="0 0 0.0068">
            <joint name="middle_base3" class="segment"/>
            <geom name="middle_base3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0083"/>
            <site name="njf_marker_middle_base" pos="0 0.0083 0.0068" size="0.002"/>
            <body name="middle_mid0" pos="0 0 0.0068">
              <joint name="middle_mid0" class="segment"/>
              <geom name="middle_mid0_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0081"/>
              <body name="middle_mid1" pos="0 0 0.0068">
                <joint name="middle_mid1" class="segment"/>
                <geom name="middle_mid1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0079"/>
                <body name="middle_mid2" pos="0 0 0.0068">
                  <joint name="middle_mid2" class="segment"/>
                  <geom name="middle_mid2_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0077"/>
                  <body name="middle_mid3" pos="0 0 0.0068">
                    <joint name="middle_mid3" class="segment"/>
                    <geom name="middle_mid3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0075"/>
                    <site name="njf_marker_middle_mid" pos="0 0.0075 0.0068" size="0.002"/>
                    <body name="middle_tip0" pos="0 0 0.0068">
                      <joint name="middle_tip0" class="segment"/>
                      <geom name="middle_tip0_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0073"/>
                      <body name="middle_tip1" pos="0 0 0.0068">
                        <joint name="middle_tip1" class="segment"/>
                        <geom name="middle_tip1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0072"/>
                        <body name="middle_tip2" pos="0 0 0.0068">
                          <joint name="middle_tip2" class="segment"/>
                          <geom name="middle_tip2_shell" class="chamber" fromto="0 0 0 0 0 0.0068" size="0.0070"/>
                          <body name="middle_tip3" pos="0 0 0.0068">
                            <joint name="middle_tip3" class="segment"/>
                            <geom name="middle_tip3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0068" size="0.0068"/>
                            <site name="njf_marker_fingertip_middle" pos="0 0 0.0136" size="0.002"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
  <body name="ring_root" pos="0.01 0 0.09" quat="1 0 0 0">
    <geom name="ring_socket" type="cylinder" size="0.0094 0.004" pos="0 0 0.002" class="skin"/>
    <body name="ring_base0" pos="0 0 0.0040">
      <joint name="ring_base0" class="segment"/>
      <geom name="ring_base0_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0085"/>
      <body name="ring_base1" pos="0 0 0.0063">
        <joint name="ring_base1" class="segment"/>
        <geom name="ring_base1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0083"/>
        <body name="ring_base2" pos="0 0 0.0063">
          <joint name="ring_base2" class="segment"/>
          <geom name="ring_base2_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0081"/>
          <body name="ring_base3" pos="0 0 0.0063">
            <joint name="ring_base3" class="segment"/>
            <geom name="ring_base3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0080"/>
            <site name="njf_marker_ring_base" pos="0 0.0080 0.0063" size="0.002"/>
            <body name="ring_mid0" pos="0 0 0.0063">
              <joint name="ring_mid0" class="segment"/>
              <geom name="ring_mid0_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0078"/>
              <body name="ring_mid1" pos="0 0 0.0063">
                <joint name="ring_mid1" class="segment"/>
                <geom name="ring_mid1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0076"/>
                <body name="ring_mid2" pos="0 0 0.0063">
                  <joint name="ring_mid2" class="segment"/>
                  <geom name="ring_mid2_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0074"/>
                  <body name="ring_mid3" pos="0 0 0.0063">
                    <joint name="ring_mid3" class="segment"/>
                    <geom name="ring_mid3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0073"/>
                    <site name="njf_marker_ring_mid" pos="0 0.0073 0.0063" size="0.002"/>
                    <body name="ring_tip0" pos="0 0 0.0063">
                      <joint name="ring_tip0" class="segment"/>
                      <geom name="ring_tip0_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0071"/>
                      <body name="ring_tip1" pos="0 0 0.0063">
                        <joint name="ring_tip1" class="segment"/>
                        <geom name="ring_tip1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0069"/>
                        <body name="ring_tip2" pos="0 0 0.0063">
                          <joint name="ring_tip2" class="segment"/>
                          <geom name="ring_tip2_shell" class="chamber" fromto="0 0 0 0 0 0.0063" size="0.0067"/>
                          <body name="ring_tip3" pos="0 0 0.0063">
                            <joint name="ring_tip3" class="segment"/>
                            <geom name="ring_tip3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0063" size="0.0066"/>
                            <site name="njf_marker_fingertip_ring" pos="0 0 0.0129" size="0.002"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
  <body name="little_root" pos="0.03 0 0.09" quat="1 0 0 0">
    <geom name="little_socket" type="cylinder" size="0.0088 0.004" pos="0 0 0.002" class="skin"/>
    <body name="little_base0" pos="0 0 0.0040">
      <joint name="little_base0" class="segment"/>
      <geom name="little_base0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0080"/>
      <body name="little_base1" pos="0 0 0.0052">
        <joint name="little_base1" class="segment"/>
        <geom name="little_base1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0078"/>
        <body name="little_base2" pos="0 0 0.0052">
          <joint name="little_base2" class="segment"/>
          <geom name="little_base2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0077"/>
          <body name="little_base3" pos="0 0 0.0052">
            <joint name="little_base3" class="segment"/>
            <geom name="little_base3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0075"/>
            <site name="njf_marker_little_base" pos="0 0.0075 0.0052" size="0.002"/>
            <body name="little_mid0" pos="0 0 0.0052">
              <joint name="little_mid0" class="segment"/>
              <geom name="little_mid0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0073"/>
              <body name="little_mid1" pos="0 0 0.0052">
                <joint name="little_mid1" class="segment"/>
                <geom name="little_mid1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0072"/>
                <body name="little_mid2" pos="0 0 0.0052">
                  <joint name="little_mid2" class="segment"/>
                  <geom name="little_mid2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0070"/>
                  <body name="little_mid3" pos="0 0 0.0052">
                    <joint name="little_mid3" class="segment"/>
                    <geom name="little_mid3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0068"/>
                    <site name="njf_marker_little_mid" pos="0 0.0068 0.0052" size="0.002"/>
                    <body name="little_tip0" pos="0 0 0.0052">
                      <joint name="little_tip0" class="segment"/>
                      <geom name="little_tip0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0067"/>
                      <body name="little_tip1" pos="0 0 0.0052">
                        <joint name="little_tip1" class="segment"/>
                        <geom name="little_tip1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0065"/>
                        <body name="little_tip2" pos="0 0 0.0052">
                          <joint name="little_tip2" class="segment"/>
                          <geom name="little_tip2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0063"/>
                          <body name="little_tip3" pos="0 0 0.0052">
                            <joint name="little_tip3" class="segment"/>
                            <geom name="little_tip3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0062"/>
                            <site name="njf_marker_fingertip_little" pos="0 0 0.0113" size="0.002"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
  <body name="thumb_root" pos="0.046 -0.004 0.035" quat="0.906308 0 0.422618 0">
    <geom name="thumb_socket" type="cylinder" size="0.0105 0.004" pos="0 0 0.002" class="skin"/>
    <body name="thumb_base0" pos="0 0 0.0040">
      <joint name="thumb_base0" class="segment"/>
      <geom name="thumb_base0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0095"/>
      <body name="thumb_base1" pos="0 0 0.0052">
        <joint name="thumb_base1" class="segment"/>
        <geom name="thumb_base1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0093"/>
        <body name="thumb_base2" pos="0 0 0.0052">
          <joint name="thumb_base2" class="segment"/>
          <geom name="thumb_base2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0091"/>
          <body name="thumb_base3" pos="0 0 0.0052">
            <joint name="thumb_base3" class="segment"/>
            <geom name="thumb_base3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0089"/>
            <site name="njf_marker_thumb_base" pos="0 0.0089 0.0052" size="0.002"/>
            <body name="thumb_mid0" pos="0 0 0.0052">
              <joint name="thumb_mid0" class="segment"/>
              <geom name="thumb_mid0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0087"/>
              <body name="thumb_mid1" pos="0 0 0.0052">
                <joint name="thumb_mid1" class="segment"/>
                <geom name="thumb_mid1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0085"/>
                <body name="thumb_mid2" pos="0 0 0.0052">
                  <joint name="thumb_mid2" class="segment"/>
                  <geom name="thumb_mid2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0083"/>
                  <body name="thumb_mid3" pos="0 0 0.0052">
                    <joint name="thumb_mid3" class="segment"/>
                    <geom name="thumb_mid3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0081"/>
                    <site name="njf_marker_thumb_mid" pos="0 0.0081 0.0052" size="0.002"/>
                    <body name="thumb_tip0" pos="0 0 0.0052">
                      <joint name="thumb_tip0" class="segment"/>
                      <geom name="thumb_tip0_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0079"/>
                      <body name="thumb_tip1" pos="0 0 0.0052">
                        <joint name="thumb_tip1" class="segment"/>
                        <geom name="thumb_tip1_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0077"/>
                        <body name="thumb_tip2" pos="0 0 0.0052">
                          <joint name="thumb_tip2" class="segment"/>
                          <geom name="thumb_tip2_shell" class="chamber" fromto="0 0 0 0 0 0.0052" size="0.0075"/>
                          <body name="thumb_tip3" pos="0 0 0.0052">
                            <joint name="thumb_tip3" class="segment"/>
                            <geom name="thumb_tip3_shell" class="chamber_light" fromto="0 0 0 0 0 0.0052" size="0.0073"/>
                            <site name="njf_marker_fingertip_thumb" pos="0 0 0.0125" size="0.002"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</mujoco>
