<!--
  jointsim drivetrain "direct_drive": a frameless direct-drive torque motor (high torque
  constant, low speed, large rotor) directly on the torsion spring. Every number and its
  source: README.md here.

  torque-motor rotor (hinge "rotor") ==[ torsion spring "spring", 750 Nm/rad ]== tool (hinge "tool")
  Sign convention: the spring's length is theta_rotor - theta_tool; positive under load.
-->
<mujoco model="direct_drive">
  <compiler angle="radian"/>
  <option timestep="1e-5" integrator="RK4">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="hinge" axis="0 0 1"/>
  </default>

  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <body name="rotor_body" pos="0 0 0">
      <joint name="rotor" damping="5.0e-3"/>
      <inertial pos="0 0 0" mass="4.0" diaginertia="6.0e-3 6.0e-3 1.0e-2"/>
      <geom name="rotor_geom" type="cylinder" size="0.08 0.02" rgba="0.3 0.35 0.45 1"/>
    </body>
    <body name="tool_body" pos="0 0 0.15">
      <joint name="tool"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1.0e-6 1.0e-6 1.0e-6"/>
      <geom name="tool_geom" type="cylinder" size="0.008 0.05" rgba="0.75 0.75 0.78 1"/>
    </body>
    <geom name="spring_geom" type="cylinder" pos="0 0 0.065" size="0.006 0.035" rgba="0.8 0.3 0.2 0.6"/>
  </worldbody>

  <tendon>
    <fixed name="spring" stiffness="750">
      <joint joint="rotor" coef="1"/>
      <joint joint="tool" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- k_m = 3.0 Nm/A, R = 1.0 ohm, L = 8.0e-3 H, v_max = 300 V -->
    <general name="motor" joint="rotor" dyntype="user" actdim="1" gaintype="fixed"
             gainprm="3.0" biastype="none" dynprm="1.0 8.0e-3"
             ctrllimited="true" ctrlrange="-300 300"/>
  </actuator>

  <sensor>
    <user name="current" objtype="actuator" objname="motor" dim="1" needstage="vel" datatype="real"/>
    <jointpos name="motor_angle" joint="rotor"/>
    <jointvel name="motor_speed" joint="rotor"/>
    <user name="spring_torque" objtype="tendon" objname="spring" dim="1" needstage="pos" datatype="real"/>
    <jointpos name="tool_angle" joint="tool"/>
    <jointvel name="tool_speed" joint="tool"/>
  </sensor>
</mujoco>
