<!--
  jointsim drivetrain "soft_shaft": the default test joint with a softer torsion shaft (README.md here).

  motor rotor (hinge "rotor") ==[ torsion spring "spring", 250 Nm/rad ]== tool shaft (hinge "tool")

  Every physical parameter of the bench lives here; jointsim reads them by name (models/README.md):
    rotor inertia J_m     body "rotor_body" <inertial>, about the hinge axis (z)   1.2e-3 kg m^2
    viscous friction b_m  joint "rotor" damping                                    1.0e-3 Nm s/rad
    spring stiffness k_s  tendon "spring" stiffness                                250 Nm/rad
    torque constant k_m   actuator "motor" gainprm[0]                              1.0 Nm/A
    resistance R          actuator "motor" dynprm[0]                               0.5 ohm
    inductance L          actuator "motor" dynprm[1]                               2.0e-3 H
    voltage limit v_max   actuator "motor" ctrlrange                               300 V
  Sign convention: the spring tendon's length is theta_rotor - theta_tool (the twist); the torque
  the tool feels is T_m = k_s (theta_rotor - theta_tool), so the rotor leads the tool under load.
-->
<mujoco model="soft_shaft">
  <compiler angle="radian"/>
  <option timestep="1e-5" integrator="RK4">
    <flag contact="disable"/>
  </option>

  <visual>
    <global azimuth="120" elevation="-20"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="hinge" axis="0 0 1"/>
  </default>

  <worldbody>
    <light pos="0 0 1" dir="0 0 -1"/>
    <!-- The motor sits below, the tool above; both turn about the common z axis. -->
    <body name="rotor_body" pos="0 0 0">
      <joint name="rotor" damping="1.0e-3"/>
      <inertial pos="0 0 0" mass="2.0" diaginertia="1.0e-3 1.0e-3 1.2e-3"/>
      <geom name="rotor_geom" type="cylinder" size="0.04 0.03" rgba="0.3 0.35 0.45 1"/>
      <geom name="rotor_mark" type="box" pos="0.035 0 0.031" size="0.006 0.003 0.002" rgba="1 0.8 0.1 1"/>
    </body>
    <body name="tool_body" pos="0 0 0.15">
      <joint name="tool"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1.0e-6 1.0e-6 1.0e-6"/>
      <geom name="tool_geom" type="cylinder" size="0.008 0.05" rgba="0.75 0.75 0.78 1"/>
      <geom name="tool_mark" type="box" pos="0.008 0 -0.05" size="0.004 0.002 0.002" rgba="1 0.8 0.1 1"/>
    </body>
    <!-- The torque-transducer shaft (the spring), drawn between the two; it has no mass. -->
    <geom name="spring_geom" type="cylinder" pos="0 0 0.065" size="0.006 0.035" rgba="0.8 0.3 0.2 0.6"/>
  </worldbody>

  <tendon>
    <fixed name="spring" stiffness="250">
      <joint joint="rotor" coef="1"/>
      <joint joint="tool" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- Armature circuit: activation = current i (A), ctrl = commanded voltage (V);
         jointsim's act_dyn callback integrates L di/dt = v - R i - k_m w. -->
    <general name="motor" joint="rotor" dyntype="user" actdim="1" gaintype="fixed"
             gainprm="1.0" biastype="none" dynprm="0.5 2.0e-3"
             ctrllimited="true" ctrlrange="-300 300"/>
  </actuator>

  <sensor>
    <!-- What the bench measures. -->
    <user name="current" objtype="actuator" objname="motor" dim="1" needstage="vel" datatype="real"/>
    <jointpos name="motor_angle" joint="rotor"/>
    <jointvel name="motor_speed" joint="rotor"/>
    <user name="spring_torque" objtype="tendon" objname="spring" dim="1" needstage="pos" datatype="real"/>
    <!-- Ground truth, never given to a controller. -->
    <jointpos name="tool_angle" joint="tool"/>
    <jointvel name="tool_speed" joint="tool"/>
  </sensor>
</mujoco>
