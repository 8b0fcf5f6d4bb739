<!-- cartpole-lag: a cart on a slide joint with Coulomb friction and a pole on a hinge.
     The cart is driven by a velocity servo (the "inner servo"); policies/plants/cartpole_lag.py
     integrates the commanded acceleration through a first-order lag into the servo's
     velocity reference, so the realized acceleration lags and deviates from the command. -->
<mujoco model="cartpole-lag">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 -1 2" dir="0 1 -1"/>
    <geom name="rail" type="capsule" fromto="-0.5 0 0 0.5 0 0" size="0.01" rgba="0.5 0.5 0.5 1"/>
    <body name="cart" pos="0 0 0">
      <!-- Coulomb friction (frictionloss, N) and viscous damping of the linear bearing -->
      <joint name="slider" type="slide" axis="1 0 0" frictionloss="0.8" damping="0.5"/>
      <geom name="cart" type="box" size="0.08 0.05 0.03" mass="1.0" rgba="0.2 0.4 0.8 1"/>
      <body name="pole" pos="0 0 0">
        <!-- theta = 0: upright; positive about +y -->
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.002"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 0.6" size="0.012" mass="0.12"
              rgba="0.8 0.3 0.2 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- the inner servo: force = kv (v_ref - v), limited like a real drive -->
    <velocity name="servo" joint="slider" kv="150" forcerange="-60 60"/>
  </actuator>
</mujoco>
