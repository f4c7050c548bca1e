<!-- InvertedPendulum: Gym 0.18.0 gym/envs/mujoco/assets/inverted_pendulum.xml (InvertedPendulum-v2), physics
     unchanged, for MuJoCo 2.2.2. Edit: the motor states ctrllimited="true" (as later gym releases do), so
     MuJoCo clamps ctrl to [-3, 3] whatever its default for `limited` attributes; the environment maps the
     agent's [-1, 1] onto that range and clips anyway. See README.md. -->
<mujoco model="inverted pendulum">
  <compiler inertiafromgeom="true"/>
  <default>
    <joint armature="0" damping="1" limited="true"/>
    <geom contype="0" friction="1 0.1 0.1" rgba="0.7 0.7 0 1"/>
    <tendon/>
    <motor ctrlrange="-3 3"/>
  </default>
  <option gravity="0 0 -9.81" integrator="RK4" timestep="0.02"/>
  <size nstack="3000"/>
  <worldbody>
    <!--geom name="ground" type="plane" pos="0 0 0" /-->
    <geom name="rail" pos="0 0 0" quat="0.707 0 0.707 0" rgba="0.3 0.3 0.7 1" size="0.02 1" type="capsule"/>
    <body name="cart" pos="0 0 0">
      <joint axis="1 0 0" limited="true" name="slider" pos="0 0 0" range="-1 1" type="slide"/>
      <geom name="cart" pos="0 0 0" quat="0.707 0 0.707 0" size="0.1 0.1" type="capsule"/>
      <body name="pole" pos="0 0 0">
        <joint axis="0 1 0" name="hinge" pos="0 0 0" range="-90 90" type="hinge"/>
        <geom fromto="0 0 0 0.001 0 0.6" name="cpole" rgba="0 0.7 0.7 1" size="0.049 0.3" type="capsule"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" gear="100" joint="slider" name="slide"/>
  </actuator>
</mujoco>
