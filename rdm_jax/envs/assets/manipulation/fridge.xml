<!-- close-fridge: a cabinet with a door hinged along z at its front left edge.

Cabinet: 0.24 x 0.24 x 0.4 m centred at (0, 0.2), front face at y = 0.08 (visual only).
The door (0.24 x 0.02 x 0.38 m) hangs from the hinge at (-0.12, 0.08, 0.2) with axis -z, so
a positive angle swings its free edge out towards -y; range [0, 2] rad. Handle: a vertical
bar (capsule, radius 0.012, 8 cm long) 6 cm in front of the door, at (0.2, -0.08, 0) in the
door frame. Both scenes use the same names (model, bodies, geoms) so that their MJX models share
compiled code. -->
<mujoco model="hinged-object">
  <include file="common.xml"/>
  <default>
    <default class="finger"><geom zaxis="1 0 0" pos="-0.005 0 0"/></default>
    <default class="palm"><geom zaxis="0 1 0" pos="-0.02 0 0"/></default>
  </default>
  <worldbody>
    <geom name="base" type="box" size="0.12 0.12 0.2" pos="0 0.2 0.2" material="body"/>
    <body name="object" pos="-0.12 0.08 0.2">
      <joint name="hinge" type="hinge" axis="0 0 -1" range="0 2" damping="0.02"
             armature="0.002"/>
      <geom name="panel" type="box" size="0.12 0.01 0.19" pos="0.12 -0.01 0" mass="0.5"
            conaffinity="1" material="part"/>
      <geom name="post_a" type="capsule" fromto="0.2 -0.02 0.04 0.2 -0.08 0.04"
            size="0.006" mass="0.005" material="handle"/>
      <geom name="post_b" type="capsule" fromto="0.2 -0.02 -0.04 0.2 -0.08 -0.04"
            size="0.006" mass="0.005" material="handle"/>
      <geom name="handle" type="capsule" fromto="0.2 -0.08 -0.04 0.2 -0.08 0.04"
            size="0.012" mass="0.02" conaffinity="3" friction="1.5 0.02 0.001"
            material="handle"/>
    </body>
  </worldbody>
  <include file="gripper.xml"/>
</mujoco>
