<!-- Table-top pushing scene for vfmpc.sim.PushEnv.
     Table frame: origin at the centre of the bin floor (the table top, z = 0), z up.
     Object bodies are appended at the OBJECT_SLOTS marker by vfmpc.sim.env (fixed slots whose
     shapes, sizes, colours and masses are set per episode through the model fields, so the
     model is compiled once per environment, not once per episode).
     Contact bits: table/walls contype=1 conaffinity=1, objects 3/3, pusher 2/2, so the pusher
     touches objects only (never the table or the walls). -->
<mujoco model="vfmpc_push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="1024" offheight="1024"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <default>
    <geom solref="0.02 1" solimp="0.9 0.95 0.001"/>
  </default>
  <worldbody>
    <light name="top" pos="0.1 -0.2 1.5" dir="-0.05 0.1 -1" directional="true" castshadow="false"
           diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.18 0.18 0.2 1"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.6 0.6 0.025" rgba="0.42 0.42 0.44 1"
          contype="1" conaffinity="1" friction="0.5 0.005 0.0001"/>
    <!-- low bin walls around the inner area [-{bin_half}, {bin_half}]^2 -->
    <geom name="wall_px" type="box" pos="{wall_c} 0 {wall_hz}" size="{wall_ht} {wall_len} {wall_hz}"
          rgba="0.62 0.6 0.56 1" contype="1" conaffinity="1"/>
    <geom name="wall_nx" type="box" pos="-{wall_c} 0 {wall_hz}" size="{wall_ht} {wall_len} {wall_hz}"
          rgba="0.62 0.6 0.56 1" contype="1" conaffinity="1"/>
    <geom name="wall_py" type="box" pos="0 {wall_c} {wall_hz}" size="{wall_len} {wall_ht} {wall_hz}"
          rgba="0.62 0.6 0.56 1" contype="1" conaffinity="1"/>
    <geom name="wall_ny" type="box" pos="0 -{wall_c} {wall_hz}" size="{wall_len} {wall_ht} {wall_hz}"
          rgba="0.62 0.6 0.56 1" contype="1" conaffinity="1"/>
    <!-- over-the-shoulder camera; its pose is overwritten per robot id at reset -->
    <camera name="main" pos="0 -0.45 0.42" xyaxes="1 0 0 0 0.68 0.73" fovy="45"/>
    <!-- the pusher: a vertical rod lowered from above, position-controlled in x, y (and z) -->
    <body name="pusher" pos="0 0 {pusher_z0}" gravcomp="1">
      <joint name="pusher_x" type="slide" axis="1 0 0" range="-{pusher_lim} {pusher_lim}" damping="{pusher_damping}"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" range="-{pusher_lim} {pusher_lim}" damping="{pusher_damping}"/>
      <joint name="pusher_z" type="slide" axis="0 0 1" range="0 {pusher_lift}" damping="{pusher_damping}"/>
      <inertial pos="0 0 0.1" mass="0.5" diaginertia="0.002 0.002 0.0001"/>
      <geom name="pusher_rod" type="capsule" fromto="0 0 {pusher_r} 0 0 0.8" size="{pusher_r}"
            rgba="0.93 0.93 0.9 1" contype="2" conaffinity="2" friction="0.3 0.005 0.0001"/>
      <site name="pusher_tip" pos="0 0 0" size="0.004"/>
    </body>
    <!-- OBJECT_SLOTS -->
  </worldbody>
  <actuator>
    <position name="act_x" joint="pusher_x" kp="{pusher_kp}" forcerange="-25 25"/>
    <position name="act_y" joint="pusher_y" kp="{pusher_kp}" forcerange="-25 25"/>
    <position name="act_z" joint="pusher_z" kp="{pusher_kp}" forcerange="-25 25"/>
  </actuator>
</mujoco>
