<!-- A 7-DoF arm with the kinematic structure of the KUKA LWR 4+, written for jlearn.
     Kinematics only: units metres, gravity off, no contacts; the geoms are for mass and
     pictures only.

     Structure: seven hinges whose axes, in the zero pose (arm straight up), are
     z, y, z, y, z, y, z: the DH chain with a_i = 0 and alpha_i = -pi/2, +pi/2, -pi/2,
     +pi/2, -pi/2, +pi/2, 0 (the public LWR 4+ table up to the sign convention of joints
     2, 4, 6), theta offsets 0, d = 0.31, 0, 0.40, 0, 0.39, 0, 0.078 (+ tool).
     Link offsets (the public LWR 4+ values, as quoted in issue 22):
       base to shoulder (joints 1-2 axes meet)  d1 = 0.31 m
       shoulder to elbow (joints 3-4 meet)      d3 = 0.40 m
       elbow to wrist (joints 5-6-7 meet)       d5 = 0.39 m
       wrist to flange                          d7 = 0.078 m
     Joint limits (the public LWR 4+ values): +-170 deg for joints 1, 3, 5, 7;
     +-120 deg for joints 2, 4, 6.
     Tool: site "tool" 0.10 m along the flange z axis, with the flange's orientation.
     jlearn.arm.load(..., tool_offset=d) moves it to d along the flange z, and
     load(..., link_lengths={"link4": l}) sets a body's distance from its parent
     (link2: d1, link4: d3, link6: d5, flange: d7).
     Joint 6 at 0 puts the axes of joints 5 and 7 on one line (the wrist singularity).
     Keyframe "home": the pose study's initial configuration (elbow and wrist bent). -->
<mujoco model="kuka_lwr">
  <compiler angle="degree" autolimits="true"/>
  <option gravity="0 0 0"/>
  <default>
    <joint type="hinge" limited="true"/>
    <geom type="capsule" size="0.05" contype="0" conaffinity="0" density="1000"/>
    <default class="j1357">
      <joint axis="0 0 1" range="-170 170"/>
    </default>
    <default class="j246">
      <joint axis="0 1 0" range="-120 120"/>
    </default>
  </default>
  <worldbody>
    <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 0.05"/>
    <body name="link1">
      <joint name="joint1" class="j1357"/>
      <geom fromto="0 0 0.10 0 0 0.31"/>
      <body name="link2" pos="0 0 0.31">
        <joint name="joint2" class="j246"/>
        <geom fromto="0 0 0 0 0 0.20"/>
        <body name="link3">
          <joint name="joint3" class="j1357"/>
          <geom fromto="0 0 0.20 0 0 0.40"/>
          <body name="link4" pos="0 0 0.40">
            <joint name="joint4" class="j246"/>
            <geom fromto="0 0 0 0 0 0.20"/>
            <body name="link5">
              <joint name="joint5" class="j1357"/>
              <geom fromto="0 0 0.20 0 0 0.39"/>
              <body name="link6" pos="0 0 0.39">
                <joint name="joint6" class="j246"/>
                <geom type="sphere" size="0.06"/>
                <body name="link7">
                  <joint name="joint7" class="j1357"/>
                  <geom type="cylinder" size="0.04 0.03" pos="0 0 0.048"/>
                  <body name="flange" pos="0 0 0.078">
                    <geom type="box" size="0.01 0.01 0.05" pos="0 0 0.05"/>
                    <site name="flange"/>
                    <site name="tool" pos="0 0 0.10"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <keyframe>
    <key name="home" qpos="0 0.7 0 1.3 0 1.0 0"/>
  </keyframe>
</mujoco>
