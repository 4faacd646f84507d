<!--
  Ball-in-a-Cup for MJX: a 7-DOF anthropomorphic arm (3 shoulder, 1 elbow, 3 wrist hinges) holding a cup,
  and a ball on a 0.4 m string (a length-limited spatial tendon, slack below L, taut at L).

  Geometry, in metres and kilograms (human-like, see Winter's anthropometric tables):
    shoulder at (0, 0, 1.40); upper arm 0.32 m / 2.0 kg; forearm 0.30 m / 1.2 kg; hand 0.08 m / 0.45 kg.
    At q = 0 the upper arm hangs down, the forearm points forward (+x), the cup opens up (+z).
  Cup: octagonal, 8 box walls + a box bottom (MJX collides sphere-box exactly as C MuJoCo does; capsule or
    cylinder walls are collided by SDF in MJX and diverge from C). Inner radius 0.045 m (to the wall faces),
    depth 0.09 m, wall thickness 0.006 m. The cup body's frame sits at the centre of the inner bottom face.
  Ball: radius 0.02 m, 0.03 kg, free joint. Only ball-cup pairs collide (contype/conaffinity).
  Solver: Newton, few iterations (measured against C MuJoCo in tests/test_env.py and benchmarks/).
-->
<mujoco model="ballcup">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" solver="Newton" iterations="4" ls_iterations="8"
          tolerance="1e-5" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="1M"/>

  <default>
    <joint damping="0.8" armature="0.02" limited="true"/>
    <geom contype="0" conaffinity="0" density="0" rgba="0.75 0.6 0.45 1"/>
    <motor ctrllimited="true"/>
    <default class="cup">
      <geom type="box" contype="1" conaffinity="0" condim="3" friction="0.5 0.005 0.0001" rgba="0.8 0.2 0.2 0.6"
            solref="0.005 1"/>
    </default>
  </default>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <worldbody>
    <light pos="0 -1.5 3" dir="0 0.5 -1"/>
    <geom name="floor" type="plane" size="2 2 0.05" rgba="0.9 0.9 0.9 1"/>
    <geom name="torso" type="box" size="0.1 0.17 0.3" pos="-0.05 0.2 1.15" rgba="0.5 0.5 0.6 1"/>
    <body name="upper_arm" pos="0 0 1.4">
      <joint name="shoulder_flex" axis="0 1 0" range="-1.6 1.6"/>
      <joint name="shoulder_abd" axis="1 0 0" range="-1.6 0.8"/>
      <joint name="shoulder_rot" axis="0 0 1" range="-1.5 1.5"/>
      <geom name="upper_arm" type="capsule" fromto="0 0 0 0 0 -0.32" size="0.045" mass="2.0"/>
      <body name="forearm" pos="0 0 -0.32">
        <joint name="elbow" axis="0 1 0" range="-1.5 1.0"/>
        <geom name="forearm" type="capsule" fromto="0 0 0 0.30 0 0" size="0.035" mass="1.2"/>
        <body name="hand" pos="0.30 0 0">
          <joint name="wrist_rot" axis="1 0 0" range="-1.5 1.5" damping="0.3" armature="0.01"/>
          <joint name="wrist_flex" axis="0 1 0" range="-1.2 1.2" damping="0.3" armature="0.01"/>
          <joint name="wrist_dev" axis="0 0 1" range="-0.8 0.8" damping="0.3" armature="0.01"/>
          <geom name="hand" type="box" size="0.045 0.035 0.015" pos="0.04 0 0" mass="0.45"/>
          <body name="cup" pos="0.08 0 0.03">
            <geom name="cup_bottom" class="cup" size="0.0510 0.0510 0.0030" pos="0 0 -0.0030" mass="0.05"/>
          <geom name="cup_wall0" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="0.04800 0.00000 0.0450" euler="0 0 0.000000"/>
          <geom name="cup_wall1" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="0.03394 0.03394 0.0450" euler="0 0 0.785398"/>
          <geom name="cup_wall2" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="0.00000 0.04800 0.0450" euler="0 0 1.570796"/>
          <geom name="cup_wall3" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="-0.03394 0.03394 0.0450" euler="0 0 2.356194"/>
          <geom name="cup_wall4" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="-0.04800 0.00000 0.0450" euler="0 0 3.141593"/>
          <geom name="cup_wall5" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="-0.03394 -0.03394 0.0450" euler="0 0 3.926991"/>
          <geom name="cup_wall6" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="-0.00000 -0.04800 0.0450" euler="0 0 4.712389"/>
          <geom name="cup_wall7" class="cup" mass="0.0125" size="0.0030 0.02164 0.0450" pos="0.03394 -0.03394 0.0450" euler="0 0 5.497787"/>
            <site name="cup" pos="0 0 0" size="0.005"/>
            <site name="rim" pos="0 0 0.09" size="0.005"/>
            <site name="string_anchor" pos="0 0 -0.0060" size="0.004"/>
          </body>
        </body>
      </body>
    </body>
    <body name="ball" pos="0.38 0 0.704">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.02" mass="0.03" contype="0" conaffinity="1" condim="3"
            friction="0.5 0.005 0.0001" rgba="0.9 0.8 0.1 1"/>
      <site name="ball" pos="0 0 0" size="0.004"/>
    </body>
  </worldbody>

  <tendon>
    <spatial name="string" limited="true" range="0 0.4" width="0.002" solreflimit="0.005 1" rgba="0.2 0.2 0.2 1">
      <site site="string_anchor"/>
      <site site="ball"/>
    </spatial>
  </tendon>

  <actuator>
    <motor name="shoulder_flex" joint="shoulder_flex" ctrlrange="-80 80"/>
    <motor name="shoulder_abd" joint="shoulder_abd" ctrlrange="-80 80"/>
    <motor name="shoulder_rot" joint="shoulder_rot" ctrlrange="-50 50"/>
    <motor name="elbow" joint="elbow" ctrlrange="-60 60"/>
    <motor name="wrist_rot" joint="wrist_rot" ctrlrange="-15 15"/>
    <motor name="wrist_flex" joint="wrist_flex" ctrlrange="-15 15"/>
    <motor name="wrist_dev" joint="wrist_dev" ctrlrange="-15 15"/>
  </actuator>

  <keyframe>
    <!-- the arm's nominal posture; env.py places the ball hanging at rest below the cup -->
    <key name="home" qpos="0 0 0 0 0 0 0  0.38 0 0.704 1 0 0 0"/>
  </keyframe>
</mujoco>
