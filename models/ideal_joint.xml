<!--
  The ideal screw joint: the tool shaft (hinge "tool") turning a real screw (hinge "screw",
  inertia J_s = 1e-6 kg m^2) through a rigid coupling (equality "tool_on_screw"). jointsim applies
  the screw-joint torque law to "screw" through a MuJoCo passive-force callback; the coupling's
  constraint torque is then the torque the tool should feel, T_ideal = J_s dw_t/dt + T(theta_t).
-->
<mujoco model="ideal_joint">
  <compiler angle="radian"/>
  <option timestep="1e-5" integrator="RK4">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="hinge" axis="0 0 1"/>
  </default>

  <worldbody>
    <body name="tool_body" pos="0 0 0.1">
      <joint name="tool"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1.0e-6 1.0e-6 1.0e-6"/>
      <geom name="tool_geom" type="cylinder" size="0.008 0.05" rgba="0.75 0.75 0.78 1"/>
    </body>
    <body name="screw_body" pos="0 0 0">
      <joint name="screw"/>
      <inertial pos="0 0 0" mass="0.01" diaginertia="1.0e-6 1.0e-6 1.0e-6"/>
      <geom name="screw_geom" type="cylinder" size="0.005 0.04" rgba="0.6 0.6 0.2 1"/>
    </body>
  </worldbody>

  <equality>
    <joint name="tool_on_screw" joint1="screw" joint2="tool" solref="5e-5 1" solimp="0.9999 0.9999 0.001"/>
  </equality>

  <sensor>
    <jointpos name="tool_angle" joint="tool"/>
    <jointvel name="tool_speed" joint="tool"/>
    <jointpos name="screw_angle" joint="screw"/>
  </sensor>
</mujoco>
