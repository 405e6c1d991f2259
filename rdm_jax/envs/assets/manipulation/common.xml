<!-- Options, defaults, assets and the table shared by the manipulation scenes. No gravity:
the gripper is position-controlled and the hinged parts stay where they are left (damped
hinges). Euler with implicit joint damping; 10 ms steps (the env takes FRAME_SKIP of them). -->
<mujoco>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" cone="pyramidal"
          iterations="6" ls_iterations="6"/>
  <default>
    <!-- solimp 0.95-0.99 (MuJoCo default 0.9-0.95): a stiffer contact, without which MJX
         lets the squeezed handle creep out of the fingers. -->
    <geom contype="0" conaffinity="0" condim="3" friction="1 0.02 0.001"
          solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
    <texture type="2d" name="grid" builtin="checker" rgb1="0.55 0.45 0.35"
             rgb2="0.5 0.4 0.3" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
    <material name="body" rgba="0.75 0.75 0.8 1"/>
    <material name="part" rgba="0.35 0.55 0.8 1"/>
    <material name="handle" rgba="0.8 0.2 0.2 1"/>
  </asset>
  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <map znear=".01"/>
  </visual>
  <worldbody>
    <light pos="0 -0.5 1.5" dir="0 0.3 -1"/>
    <camera name="front" pos="0.75 -0.75 0.6" xyaxes="1 1 0 -0.35 0.35 0.85"/>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02" material="table"/>
  </worldbody>
</mujoco>
