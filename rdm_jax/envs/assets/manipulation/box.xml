<!-- open-box / close-box: a box with a lid hinged along x at its back top edge.

Base: 0.2 x 0.2 x 0.12 m centred at (0, 0.15), top at z = 0.12 (visual only). The lid
(0.2 x 0.2 x 0.016 m) hangs from the hinge at (0, 0.25, 0.12) with axis -x, so a positive
angle lifts the front edge; range [0, 2] rad. Handle: a horizontal bar (capsule, radius
0.012, along x) 6 cm in front of the lid's front edge, at (0, -0.26, 0.008) in the lid
frame. Both scenes use the same names (model, bodies, geoms) so that their MJX models share
compiled code. -->
<mujoco model="hinged-object">
  <include file="common.xml"/>
  <default>
    <default class="finger"><geom zaxis="0 0 1" pos="0 0 0.015"/></default>
    <default class="palm"><geom zaxis="0 1 0" pos="0 0 0.062"/></default>
  </default>
  <worldbody>
    <geom name="base" type="box" size="0.1 0.1 0.06" pos="0 0.15 0.06" material="body"/>
    <body name="object" pos="0 0.25 0.12">
      <joint name="hinge" type="hinge" axis="-1 0 0" range="0 2" damping="0.02"
             armature="0.002"/>
      <geom name="panel" type="box" size="0.1 0.1 0.008" pos="0 -0.1 0.008" mass="0.2"
            conaffinity="1" material="part"/>
      <geom name="post_a" type="capsule" fromto="-0.04 -0.2 0.008 -0.04 -0.26 0.008"
            size="0.006" mass="0.005" material="handle"/>
      <geom name="post_b" type="capsule" fromto="0.04 -0.2 0.008 0.04 -0.26 0.008"
            size="0.006" mass="0.005" material="handle"/>
      <geom name="handle" type="capsule" fromto="-0.04 -0.26 0.008 0.04 -0.26 0.008"
            size="0.012" mass="0.02" conaffinity="3" friction="1.5 0.02 0.001"
            material="handle"/>
    </body>
  </worldbody>
  <include file="gripper.xml"/>
</mujoco>
