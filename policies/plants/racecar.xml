<!-- racecar: a 1:6 RC car as a rigid body in the plane (slide x, slide y, hinge yaw through
     its centre of mass). No contacts: policies/plants/racecar.py computes the tire forces
     (single-track model, friction ellipse) every physics step and applies them as
     generalized forces; MuJoCo integrates the body. Geometry: 0.45 m wheelbase (front axle
     0.20 m ahead of the centre of mass), 0.30 m track, 0.11 m wheels. -->
<mujoco model="racecar">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="RK4" gravity="0 0 0"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="3 3 8" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="12 8 0.1" pos="3 3 0" rgba="0.85 0.85 0.85 1"/>
    <body name="car" pos="0 0 0.06">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <!-- 6 kg; yaw inertia of the chassis, battery and wheels about the centre of mass -->
      <inertial pos="0 0 0" mass="6.0" diaginertia="0.05 0.25 0.27"/>
      <geom name="chassis" type="box" size="0.30 0.12 0.04" pos="0.025 0 0.02" rgba="0.8 0.1 0.1 1" mass="0"/>
      <geom name="front-left" type="cylinder" size="0.055 0.03" pos="0.20 0.15 -0.005" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" mass="0"/>
      <geom name="front-right" type="cylinder" size="0.055 0.03" pos="0.20 -0.15 -0.005" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" mass="0"/>
      <geom name="rear-left" type="cylinder" size="0.055 0.03" pos="-0.25 0.15 -0.005" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" mass="0"/>
      <geom name="rear-right" type="cylinder" size="0.055 0.03" pos="-0.25 -0.15 -0.005" euler="1.5708 0 0" rgba="0.1 0.1 0.1 1" mass="0"/>
    </body>
  </worldbody>
</mujoco>
