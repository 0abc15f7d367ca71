<!-- A 6-joint test arm of hinge joints, not one of jlearn's packaged models: links 0.25,
     0.18, 0.22, 0.12 m, axes z, x, x, z, y, x (other than the KUKA structure's z, y
     alternation), every joint limited (ranges in radians), a "home" keyframe, the reported
     site named "pen".
     Used by tests/test_user_arm.py: the pose experiment on a user's MJCF arm. -->
<mujoco model="arm6">
  <compiler angle="radian"/>
  <option gravity="0 0 0"/>
  <default>
    <joint type="hinge" limited="true"/>
    <geom type="capsule" size="0.02" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="b1">
      <joint name="j1" axis="0 0 1" range="-2.0 2.0"/>
      <geom fromto="0 0 0 0 0 0.25"/>
      <body name="b2" pos="0 0 0.25">
        <joint name="j2" axis="1 0 0" range="-1.8 1.8"/>
        <geom fromto="0 0 0 0 0 0.18"/>
        <body name="b3" pos="0 0 0.18">
          <joint name="j3" axis="1 0 0" range="-2.2 2.2"/>
          <geom fromto="0 0 0 0 0.22 0"/>
          <body name="b4" pos="0 0.22 0">
            <joint name="j4" axis="0 0 1" range="-2.5 2.5"/>
            <geom fromto="0 0 0 0 0.12 0"/>
            <body name="b5" pos="0 0.12 0">
              <joint name="j5" axis="0 1 0" range="-2.5 2.5"/>
              <geom type="sphere" size="0.03"/>
              <body name="b6">
                <joint name="j6" axis="1 0 0" range="-2.0 2.0"/>
                <geom fromto="0 0 0 0 0.06 0"/>
                <site name="pen" pos="0 0.08 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <keyframe>
    <key name="home" qpos="0.2 0.6 -0.9 0.3 0.4 0.5"/>
  </keyframe>
</mujoco>
