<!--
  Ackermann-steered car for MuJoCo / MJX (magic-jax, issue 11): the analytic car's constants
  (magic_jax.ackermann.CarParams, the F1TENTH gym's 1/5-scale set: m 15.32 kg, I_z 0.643 kg m^2,
  l_f 0.2725 m, l_r 0.2585 m) as a rigid chassis with four wheels.

    chassis      free joint; its inertial is chosen so that the whole car (chassis + knuckles + wheels)
                 has m = 15.32 kg, I_z = 0.643 kg m^2 about the centre of mass, and the centre of mass
                 l_f = 0.2725 m behind the front axle, l_r = 0.2585 m ahead of the rear one
                 (envs/mjx_ackermann.car_constants computes them from the compiled model; a test checks).
                 The centre of mass is at wheel-centre height, so braking and cornering shift no load
                 between the axles (as in the bicycle model the controller assumes).
    steering     front knuckles on hinges about z (range +-0.5 rad), position servos; the world turns the
                 bicycle angle delta into the inner and outer angles of Ackermann geometry,
                 cot(delta_o) - cot(delta_i) = W / L, with track width W = 0.31 m.
    wheels       spheres of radius 0.08 m (MJX collides spheres with planes and height fields, not
                 cylinders), each on a rolling hinge about its axle; four speed servos (ctrl = wheel surface
                 speed [m/s], gear = radius, first-order command filter tau 0.25 s, 400 N/(m/s), +-40 N)
                 driven by the world's electronic differential (each wheel at its kinematic speed).
    contacts     no geom collides by contype/conaffinity; the only contacts are the explicit
                 wheel-floor <pair>s below, whose friction and friction softness the world writes every
                 control step from the terrain under each wheel.
-->
<mujoco model="car">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="4" ls_iterations="8" solver="Newton" cone="elliptic" integrator="Euler">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" condim="3"/>
    <default class="wheel">
      <geom type="sphere" size="0.08" mass="0.4" rgba="0.1 0.1 0.1 1"/>
      <joint type="hinge" axis="0 1 0" armature="0.005" damping="0"/>
    </default>
    <default class="steer">
      <joint type="hinge" axis="0 0 1" range="-0.5 0.5" armature="0.01" damping="2.0"/>
    </default>
    <default class="drive">
      <general dyntype="filterexact" dynprm="0.25" gaintype="fixed" gainprm="400" biastype="affine"
               biasprm="0 0 -400" gear="0.08" ctrlrange="-5 5" forcerange="-40 40"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.6 0.6 0.6 1"/>
    <body name="chassis" pos="0 0 0.08">
      <freejoint name="root"/>
      <inertial pos="-0.00282 0 0" mass="13.62" diaginertia="0.08 0.40 0.478"/>
      <geom name="body" type="box" size="0.30 0.12 0.04" pos="0 0 0.06" mass="0" rgba="0.7 0.15 0.1 1"/>
      <site name="imu" pos="0 0 0"/>
      <body name="knuckle_fl" pos="0.2725 0.155 0">
        <joint name="steer_fl" class="steer"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="wheel_fl" childclass="wheel"><joint name="wfl"/><geom name="wfl"/></body>
      </body>
      <body name="knuckle_fr" pos="0.2725 -0.155 0">
        <joint name="steer_fr" class="steer"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <body name="wheel_fr" childclass="wheel"><joint name="wfr"/><geom name="wfr"/></body>
      </body>
      <body name="wheel_rl" pos="-0.2585 0.155 0" childclass="wheel"><joint name="wrl"/><geom name="wrl"/></body>
      <body name="wheel_rr" pos="-0.2585 -0.155 0" childclass="wheel"><joint name="wrr"/><geom name="wrr"/></body>
    </body>
  </worldbody>

  <contact>
    <pair name="floor_wfl" geom1="floor" geom2="wfl" condim="3" friction="0.9 0.9 0.005 0.0001 0.0001" solref="0.02 1" solimp="0.3 0.95 0.004"/>
    <pair name="floor_wfr" geom1="floor" geom2="wfr" condim="3" friction="0.9 0.9 0.005 0.0001 0.0001" solref="0.02 1" solimp="0.3 0.95 0.004"/>
    <pair name="floor_wrl" geom1="floor" geom2="wrl" condim="3" friction="0.9 0.9 0.005 0.0001 0.0001" solref="0.02 1" solimp="0.3 0.95 0.004"/>
    <pair name="floor_wrr" geom1="floor" geom2="wrr" condim="3" friction="0.9 0.9 0.005 0.0001 0.0001" solref="0.02 1" solimp="0.3 0.95 0.004"/>
  </contact>

  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="100" ctrlrange="-0.5 0.5"/>
    <position name="steer_fr" joint="steer_fr" kp="100" ctrlrange="-0.5 0.5"/>
    <general name="wfl" class="drive" joint="wfl"/>
    <general name="wfr" class="drive" joint="wfr"/>
    <general name="wrl" class="drive" joint="wrl"/>
    <general name="wrr" class="drive" joint="wrr"/>
  </actuator>
</mujoco>
