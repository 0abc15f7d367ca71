<!-- Planar three-link arm of the reaching experiment (reach-protocol.md, "The arm").
     Lengths in decimetres: links 3.0, 2.5, 2.0 (reach 7.5). Hinges about z; the tip
     site ends the last link. No contacts: only kinematics is used. -->
<mujoco model="planar3">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 0"/>
  <default>
    <joint type="hinge" axis="0 0 1"/>
    <geom type="capsule" size="0.1" contype="0" conaffinity="0" density="100"/>
  </default>
  <worldbody>
    <body name="link1">
      <joint name="joint1"/>
      <geom fromto="0 0 0 3.0 0 0"/>
      <body name="link2" pos="3.0 0 0">
        <joint name="joint2"/>
        <geom fromto="0 0 0 2.5 0 0"/>
        <body name="link3" pos="2.5 0 0">
          <joint name="joint3"/>
          <geom fromto="0 0 0 2.0 0 0"/>
          <site name="tip" pos="2.0 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
