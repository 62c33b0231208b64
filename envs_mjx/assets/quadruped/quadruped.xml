<!-- A 12-joint quadruped of the Unitree A1 class (about 12.5 kg, 0.2 m thigh and calf links),
     written for autosafe-jax: simple geometry (hip abduction about x, hip and knee pitch about y,
     no lateral thigh offset) so that the leg kinematics are analytic, torque (motor) actuators
     limited to the A1's 33.5 N m, and contacts only between the foot spheres and a heightfield
     floor (MJX collides heightfields with spheres). The heightfield starts flat; the environment
     writes a random block terrain into hfield_data every episode. -->
<mujoco model="autosafe quadruped">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0025" iterations="4" ls_iterations="6">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1"/>
    <joint damping="0.05" armature="0.01" frictionloss="0"/>
    <motor ctrlrange="-33.5 33.5"/>
    <default class="abduction">
      <joint axis="1 0 0" range="-0.8 0.8"/>
    </default>
    <default class="hip">
      <joint axis="0 1 0" range="-1.0 3.0"/>
    </default>
    <default class="knee">
      <joint axis="0 1 0" range="-2.7 -0.3"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.02" pos="0 0 -0.2" contype="1" conaffinity="0" friction="0.8"
        rgba="0.2 0.2 0.2 1"/>
    </default>
  </default>

  <asset>
    <hfield name="terrain" nrow="61" ncol="121" size="6.0 3.0 0.04 0.05"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="hfield" hfield="terrain" pos="3.0 0 -0.02" contype="0" conaffinity="1"
      rgba="0.4 0.5 0.4 1"/>
    <body name="trunk" pos="0 0 0.24">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="5.0" diaginertia="0.0158 0.0377 0.0456"/>
      <geom type="box" size="0.1335 0.097 0.057"/>
      <body name="FR_hip" pos="0.183 -0.13 0">
        <inertial pos="0 0 0" mass="0.7" diaginertia="0.0005 0.0008 0.0005"/>
        <joint name="FR_abduction" class="abduction"/>
        <body name="FR_thigh">
          <inertial pos="0 0 -0.03" mass="1.0" diaginertia="0.005 0.005 0.0008"/>
          <joint name="FR_hip" class="hip"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02"/>
          <body name="FR_calf" pos="0 0 -0.2">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.00005"/>
            <joint name="FR_knee" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
            <geom name="FR_foot" class="foot"/>
          </body>
        </body>
      </body>
      <body name="FL_hip" pos="0.183 0.13 0">
        <inertial pos="0 0 0" mass="0.7" diaginertia="0.0005 0.0008 0.0005"/>
        <joint name="FL_abduction" class="abduction"/>
        <body name="FL_thigh">
          <inertial pos="0 0 -0.03" mass="1.0" diaginertia="0.005 0.005 0.0008"/>
          <joint name="FL_hip" class="hip"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02"/>
          <body name="FL_calf" pos="0 0 -0.2">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.00005"/>
            <joint name="FL_knee" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
            <geom name="FL_foot" class="foot"/>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.183 -0.13 0">
        <inertial pos="0 0 0" mass="0.7" diaginertia="0.0005 0.0008 0.0005"/>
        <joint name="RR_abduction" class="abduction"/>
        <body name="RR_thigh">
          <inertial pos="0 0 -0.03" mass="1.0" diaginertia="0.005 0.005 0.0008"/>
          <joint name="RR_hip" class="hip"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02"/>
          <body name="RR_calf" pos="0 0 -0.2">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.00005"/>
            <joint name="RR_knee" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
            <geom name="RR_foot" class="foot"/>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.183 0.13 0">
        <inertial pos="0 0 0" mass="0.7" diaginertia="0.0005 0.0008 0.0005"/>
        <joint name="RL_abduction" class="abduction"/>
        <body name="RL_thigh">
          <inertial pos="0 0 -0.03" mass="1.0" diaginertia="0.005 0.005 0.0008"/>
          <joint name="RL_hip" class="hip"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02"/>
          <body name="RL_calf" pos="0 0 -0.2">
            <inertial pos="0 0 -0.1" mass="0.2" diaginertia="0.001 0.001 0.00005"/>
            <joint name="RL_knee" class="knee"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.012"/>
            <geom name="RL_foot" class="foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FR_abduction" joint="FR_abduction"/>
    <motor name="FR_hip" joint="FR_hip"/>
    <motor name="FR_knee" joint="FR_knee"/>
    <motor name="FL_abduction" joint="FL_abduction"/>
    <motor name="FL_hip" joint="FL_hip"/>
    <motor name="FL_knee" joint="FL_knee"/>
    <motor name="RR_abduction" joint="RR_abduction"/>
    <motor name="RR_hip" joint="RR_hip"/>
    <motor name="RR_knee" joint="RR_knee"/>
    <motor name="RL_abduction" joint="RL_abduction"/>
    <motor name="RL_hip" joint="RL_hip"/>
    <motor name="RL_knee" joint="RL_knee"/>
  </actuator>
</mujoco>
