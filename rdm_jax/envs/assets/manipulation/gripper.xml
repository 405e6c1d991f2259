<!-- Parallel gripper shared by the manipulation tasks (rdm_jax/envs/manipulation.py).

The body origin is the grip point. Three slide joints move it in world x, y, z (qpos = world
position); two finger slides open it along y (qpos = each finger's distance from the grip
point). All five are driven by position actuators. The scene orients the fingers and the
palm through the default classes "finger" and "palm" so that both cross the handle bar at
right angles (contact normals along y for the fingers, along the bar's approach direction
for the palm, whatever the grasp offset). Collisions: fingers (contype 1) touch the
handle and the panel (conaffinity 1 and 3); the palm (contype 2) touches only the handle
(conaffinity 3). -->
<mujoco>
  <worldbody>
    <body name="gripper" pos="0 0 0">
      <joint name="grip_x" type="slide" axis="1 0 0" damping="60" armature="0.01"/>
      <joint name="grip_y" type="slide" axis="0 1 0" damping="60" armature="0.01"/>
      <joint name="grip_z" type="slide" axis="0 0 1" damping="60" armature="0.01"/>
      <geom name="palm" class="palm" type="capsule" size="0.008 0.045" mass="0.5"
            contype="2" rgba="0.25 0.25 0.3 1"/>
      <body name="finger_left" pos="0 0 0">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04" damping="40"
               armature="0.001"/>
        <geom name="finger_left" class="finger" type="capsule" size="0.009 0.035"
              mass="0.1" contype="1" friction="1.5 0.02 0.001" rgba="0.85 0.55 0.2 1"/>
      </body>
      <body name="finger_right" pos="0 0 0">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04" damping="40"
               armature="0.001"/>
        <geom name="finger_right" class="finger" type="capsule" size="0.009 0.035"
              mass="0.1" contype="1" friction="1.5 0.02 0.001" rgba="0.85 0.55 0.2 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="grip_x" joint="grip_x" kp="2000" ctrlrange="-0.4 0.4"/>
    <position name="grip_y" joint="grip_y" kp="2000" ctrlrange="-0.45 0.45"/>
    <position name="grip_z" joint="grip_z" kp="2000" ctrlrange="0.02 0.6"/>
    <position name="finger_left" joint="finger_left" kp="400" ctrlrange="0 0.04"/>
    <position name="finger_right" joint="finger_right" kp="400" ctrlrange="0 0.04"/>
  </actuator>
</mujoco>
