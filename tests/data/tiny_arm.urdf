<?xml version="1.0" encoding="utf-8"?>
<!-- Test fixture, written by hand (not generated): a tiny 3-revolute-joint arm for tests/test_robot.py.
     joint1 turns about z at height 0.1; joint2 about +y at 0.2 above joint1; joint3 about -y,
     0.3 along link2's x; the fixed tip is 0.25 along link3's x. Hand-computed position for
     angles (a, b, c): r = 0.3 cos b + 0.25 cos(b - c), x = r cos a, y = r sin a,
     z = 0.3 - 0.3 sin b - 0.25 sin(b - c). The encoding declaration is deliberate (read as bytes). -->
<robot name="tiny_arm">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0" upper="2.0" effort="1" velocity="1"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="link3"/>
    <child link="tip"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
  </joint>
</robot>
