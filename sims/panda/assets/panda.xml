<!--
  Franka Emika Panda, written for odeplan from Franka's published kinematics
  (modified DH: d1 = 0.333, d3 = 0.316, a3 = 0.0825, a4 = -0.0825, d5 = 0.384,
  a6 = 0.088, flange d = 0.107), joint position, velocity and torque limits, and
  link masses. Links are capsules (collision and visual at once) so rendering
  stays cheap; inertias follow from the capsules and the published link masses.
  The arm is torque actuated (87 Nm joints 1-4, 12 Nm joints 5-7); the two
  fingers are coupled and driven by one force actuator (70 N).
-->
<mujocoinclude>
  <body name="link0" childclass="panda">
    <geom class="panda_link" type="cylinder" size="0.07 0.07" pos="0 0 0.07" mass="0.63"/>
    <body name="link1" pos="0 0 0.333">
      <joint name="joint1" range="-2.8973 2.8973"/>
      <geom class="panda_link" fromto="0 0 -0.19 0 0 -0.02" size="0.06" mass="4.97"/>
      <body name="link2" quat="1 -1 0 0">
        <joint name="joint2" range="-1.7628 1.7628"/>
        <geom class="panda_link" fromto="0 0 -0.06 0 0 0.06" size="0.06" mass="0.32"/>
        <geom class="panda_link" fromto="0 0 0 0 -0.22 0" size="0.06" mass="0.32"/>
        <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
          <joint name="joint3" range="-2.8973 2.8973"/>
          <geom class="panda_link" fromto="0 0 -0.12 0 0 -0.03" size="0.055" mass="2.2"/>
          <geom class="panda_link" fromto="0 0 0 0.0825 0 0" size="0.055" mass="1.03"/>
          <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
            <joint name="joint4" range="-3.0718 -0.0698"/>
            <geom class="panda_link" fromto="0 0 -0.05 0 0 0.05" size="0.055" mass="1.8"/>
            <geom class="panda_link" fromto="0 0 0 -0.0825 0.1 0" size="0.055" mass="1.79"/>
            <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
              <joint name="joint5" range="-2.8973 2.8973"/>
              <geom class="panda_link" fromto="0 0 -0.27 0 0 -0.06" size="0.045" mass="1.23"/>
              <body name="link6" quat="1 1 0 0">
                <joint name="joint6" range="-0.0175 3.7525"/>
                <geom class="panda_link" fromto="0 0 -0.04 0 0 0.02" size="0.045" mass="0.8"/>
                <geom class="panda_link" fromto="0 0 0 0.088 0 0" size="0.04" mass="0.87"/>
                <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                  <joint name="joint7" range="-2.8973 2.8973"/>
                  <geom class="panda_link" fromto="0 0 -0.02 0 0 0.07" size="0.04" mass="0.735"/>
                  <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                    <geom class="panda_hand" type="box" size="0.025 0.1 0.03" pos="0 0 0.03" mass="0.73"/>
                    <site name="grip_site" pos="0 0 0.1034" size="0.01" rgba="1 0.2 0.2 0" group="4"/>
                    <body name="left_finger" pos="0 0 0.0584">
                      <joint name="finger_joint1" class="panda_finger" axis="0 1 0"/>
                      <geom class="panda_finger_pad" pos="0 0.009 0.032" mass="0.015"/>
                    </body>
                    <body name="right_finger" pos="0 0 0.0584">
                      <joint name="finger_joint2" class="panda_finger" axis="0 -1 0"/>
                      <geom class="panda_finger_pad" pos="0 -0.009 0.032" mass="0.015"/>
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
</mujocoinclude>
