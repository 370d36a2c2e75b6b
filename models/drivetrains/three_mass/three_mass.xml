<!--
  jointsim drivetrain "three_mass": motor rotor, coupling, in-line torque transducer with its
  flange, torsion shaft, tool adapter. Every number and its source: README.md here.

  motor rotor (hinge "rotor") ==[ coupling + transducer body "coupling" ]== transducer flange
        (hinge "flange") ==[ torsion shaft "spring", 750 Nm/rad ]== tool + adapter (hinge "tool")

  The torque transducer sits between the coupling and its flange: sensor "spring_torque"
  measures tendon "coupling" (objname), not the shaft. The difference is the flange's inertia
  torque J_f a_f - what the transducer flange costs. The tool adapter rides on the tool's
  square drive, so it is on joint "tool": the tool moves it, the bench never sees it.
  Sign convention: tendon lengths are (motor side) - (tool side); positive under load.
-->
<mujoco model="three_mass">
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
      <joint name="rotor" damping="1.0e-3"/>
      <inertial pos="0 0 0" mass="1.8" diaginertia="0.9e-3 0.9e-3 1.0e-3"/>
      <geom name="rotor_geom" type="cylinder" size="0.04 0.03" rgba="0.3 0.35 0.45 1"/>
    </body>
    <body name="flange_body" pos="0 0 0.08">
      <joint name="flange"/>
      <inertial pos="0 0 0" mass="0.4" diaginertia="2.0e-4 2.0e-4 3.0e-4"/>
      <geom name="flange_geom" type="cylinder" size="0.045 0.012" rgba="0.2 0.6 0.4 1"/>
    </body>
    <body name="tool_body" pos="0 0 0.2">
      <joint name="tool"/>
      <!-- tool shaft 1.0e-6 + square-drive adapter 5.0e-5 kg m^2 -->
      <inertial pos="0 0 0" mass="0.15" diaginertia="5.1e-5 5.1e-5 5.1e-5"/>
      <geom name="tool_geom" type="cylinder" size="0.012 0.05" rgba="0.75 0.75 0.78 1"/>
    </body>
    <geom name="spring_geom" type="cylinder" pos="0 0 0.12" size="0.006 0.03" rgba="0.8 0.3 0.2 0.6"/>
  </worldbody>

  <tendon>
    <!-- Bellows coupling in series with the transducer's measuring body. -->
    <fixed name="coupling" stiffness="6.0e4" damping="0.5">
      <joint joint="rotor" coef="1"/>
      <joint joint="flange" coef="-1"/>
    </fixed>
    <fixed name="spring" stiffness="750">
      <joint joint="flange" coef="1"/>
      <joint joint="tool" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <general name="motor" joint="rotor" dyntype="user" actdim="1" gaintype="fixed"
             gainprm="1.0" biastype="none" dynprm="0.5 2.0e-3"
             ctrllimited="true" ctrlrange="-300 300"/>
  </actuator>

  <sensor>
    <user name="current" objtype="actuator" objname="motor" dim="1" needstage="vel" datatype="real"/>
    <jointpos name="motor_angle" joint="rotor"/>
    <jointvel name="motor_speed" joint="rotor"/>
    <!-- The transducer: the torque in tendon "coupling". -->
    <user name="spring_torque" objtype="tendon" objname="coupling" dim="1" needstage="pos" datatype="real"/>
    <jointpos name="tool_angle" joint="tool"/>
    <jointvel name="tool_speed" joint="tool"/>
  </sensor>
</mujoco>
