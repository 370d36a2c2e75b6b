<!--
  jointsim drivetrain "gear_stage": a smaller, faster servo motor drives the torsion spring
  through a planetary gear stage (ratio n = 4). Every number and its source: README.md here.

  motor + gear input (hinge "rotor") ==[ gear mesh "gear_mesh" ]== gear output (hinge "gear_out")
        ==[ torsion spring "spring", 750 Nm/rad ]== tool shaft (hinge "tool")

  Coordinates: every bench joint turns at the gear OUTPUT speed (the spring's coordinates).
  The motor shaft turns n times faster; MuJoCo expresses that with the actuator's gear="4":
  the joint gets n k_m i, the back-emf sees the motor speed n w (actuator_velocity), and the
  motor's own inertia appears on joint "rotor" as armature = (J_motor + J_gear_input) n^2.
  Sign convention: tendon lengths are (motor side) - (tool side); positive under load.
-->
<mujoco model="gear_stage">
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
    <!-- Motor rotor and gear input. Their inertia is the joint's armature, reflected through the
         gear: (3.0e-5 + 1.0e-5) kg m^2 x 4^2 = 6.4e-4 kg m^2. The body only carries a token
         inertia (MuJoCo needs one); motor friction 1.0e-4 Nm s/rad x 4^2 = 1.6e-3. -->
    <body name="rotor_body" pos="0 0 0">
      <joint name="rotor" armature="6.4e-4" damping="1.6e-3"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="1.0e-7 1.0e-7 1.0e-7"/>
      <geom name="motor_geom" type="cylinder" size="0.025 0.04" rgba="0.3 0.35 0.45 1"/>
    </body>
    <!-- Planet carrier, output shaft and the spring's hub, turning at the output speed. -->
    <body name="gear_out_body" pos="0 0 0.07">
      <joint name="gear_out"/>
      <inertial pos="0 0 0" mass="0.6" diaginertia="2.0e-4 2.0e-4 2.5e-4"/>
      <geom name="gear_geom" type="cylinder" size="0.035 0.025" rgba="0.5 0.5 0.3 1"/>
    </body>
    <body name="tool_body" pos="0 0 0.2">
      <joint name="tool"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1.0e-6 1.0e-6 1.0e-6"/>
      <geom name="tool_geom" type="cylinder" size="0.008 0.05" rgba="0.75 0.75 0.78 1"/>
    </body>
    <geom name="spring_geom" type="cylinder" pos="0 0 0.125" size="0.006 0.03" rgba="0.8 0.3 0.2 0.6"/>
  </worldbody>

  <tendon>
    <!-- Torsional stiffness of the gearbox at its output (tooth and bearing compliance). -->
    <fixed name="gear_mesh" stiffness="6.0e4" damping="0.3">
      <joint joint="rotor" coef="1"/>
      <joint joint="gear_out" coef="-1"/>
    </fixed>
    <fixed name="spring" stiffness="750">
      <joint joint="gear_out" coef="1"/>
      <joint joint="tool" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- k_m = 0.3 Nm/A (motor shaft), R = 1.2 ohm, L = 3.0e-3 H, v_max = 300 V, n = 4. -->
    <general name="motor" joint="rotor" gear="4" dyntype="user" actdim="1" gaintype="fixed"
             gainprm="0.3" biastype="none" dynprm="1.2 3.0e-3"
             ctrllimited="true" ctrlrange="-300 300"/>
  </actuator>

  <sensor>
    <user name="current" objtype="actuator" objname="motor" dim="1" needstage="vel" datatype="real"/>
    <!-- The motor encoder divided by n, i.e. the rotor joint in output coordinates. -->
    <jointpos name="motor_angle" joint="rotor"/>
    <jointvel name="motor_speed" joint="rotor"/>
    <user name="spring_torque" objtype="tendon" objname="spring" dim="1" needstage="pos" datatype="real"/>
    <jointpos name="tool_angle" joint="tool"/>
    <jointvel name="tool_speed" joint="tool"/>
  </sensor>
</mujoco>
