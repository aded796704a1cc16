<!--
  grasp-stabilizer: a flexible, under-actuated, tendon-driven five-finger hand (after the
  Musashi hand of Kawaharazuka et al., ICRA 2020). Readable and loadable on its own:
      python -c "import mujoco; mujoco.MjModel.from_xml_path('hand.xml')"
  Tools and tasks are added by services/sim_hand/scene.py through MjSpec.

  Hand frame: the palm's front faces +x, fingers point +z when open, the hand's width is y.
  Fingers: three spring hinge joints each (the machined springs: stiffness, damping, armature),
  open at rest, flexing toward +x. Muscles (pull-only position servos on tendon length):
    m1  index + middle through a movable pulley (one spatial tendon, two branches, divisor 2)
    m2  ring + little  through a movable pulley
    m3  thumb flexion,  m4 thumb opposition
  The muscle range (each actuator's ctrlrange) is what the driver accepts as targets.
  Sensors: tendon length, length velocity and actuator force (tension) for each muscle; nine
  load cells as touch sensors on box sites enclosing the pads (five fingertips, four palm
  zones). MuJoCo's sensor noise attribute is never applied: noise is added, seeded, in code.
  The wrist is a free body welded, compliantly, to a mocap "arm" that scripts the arm motion,
  so impacts on the tool feed back into the hand.
-->
<mujoco model="flexible_hand">
  <compiler angle="degree" autolimits="true"/>
  <!-- Soft contacts creep under a static load: friction is a regularised constraint, so a held
       tool slides at a speed proportional to the force it bears, and with nothing happening the
       tool drifts and L_eval rises. impratio 100 makes friction 100x stiffer than the normal
       direction, which holds a tool at rest better than the noslip pass once used here (60 s at
       rest, hammer: 0.3 deg of turn against 1.4 deg with impratio 10 and noslip 2) at 60% of its
       cost a physics step: noslip needs the whole constraint projection and leaves the next
       Newton solve a warm start it has to repair (docs/scaling.md) -->
  <option timestep="0.0025" cone="elliptic" impratio="100" jacobian="sparse" integrator="implicitfast"/>
  <size memory="8M"/>

  <default>
    <!-- MuJoCo takes the larger friction of two touching geoms: the hand's pads are low (0.3) so
         that the tool's grip_friction decides the grip -->
    <!-- hand geoms touch the tool and the world, never each other (contype 1, conaffinity 0) -->
    <geom condim="4" friction="0.3 0.01 0.001" solref="0.005 1" solimp="0.9 0.95 0.001" density="1000" contype="1" conaffinity="0"/>
    <default class="finger_joint">
      <joint type="hinge" axis="0 1 0" range="0 95" stiffness="0.04" springref="-25" damping="0.01" armature="0.0002"/>
    </default>
    <default class="phalanx">
      <geom type="capsule" size="0.0085" rgba="0.85 0.75 0.65 1" mass="0.012"/>
    </default>
    <default class="pad">
      <geom type="capsule" size="0.0085" rgba="0.9 0.6 0.5 1" mass="0.008" friction="0.3 0.01 0.001"/>
    </default>
    <default class="palm_pad">
      <geom type="box" rgba="0.9 0.6 0.5 1" mass="0.005" friction="0.3 0.01 0.001"/>
    </default>
    <default class="loadcell">
      <site type="box" rgba="0.2 0.8 0.2 0.15" group="4"/>
    </default>
    <default class="muscle">
      <position kp="4000" forcerange="-120 0"/>
    </default>
    <site size="0.002" rgba="0.9 0.2 0.2 1" group="3"/>
  </default>

  <worldbody>
    <light pos="0 -1 2" dir="0 0.5 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.5 0.55 0.6 1" condim="3" conaffinity="1"/>
    <body name="arm" mocap="true" pos="0 0 0.8"/>
    <body name="hand" pos="0 0 0.8">
      <freejoint name="wrist"/>
      <geom name="palm" type="box" pos="0 0 0.05" size="0.011 0.046 0.05" rgba="0.8 0.7 0.6 1" mass="0.25"/>
      <site name="palm_centre" pos="0.012 0 0.060"/>
      <site name="m1_anchor" pos="0 0.0225 0.02"/>
      <site name="m2_anchor" pos="0 -0.0225 0.02"/>
      <site name="m3_anchor" pos="0.004 0.0 0.0"/>
      <site name="m4_anchor" pos="0.004 -0.03 0.004"/>
      <site name="index_s0" pos="0.013 0.03375 0.094"/>
      <site name="middle_s0" pos="0.013 0.01125 0.094"/>
      <site name="ring_s0" pos="0.013 -0.01125 0.094"/>
      <site name="little_s0" pos="0.013 -0.03375 0.094"/>
      <geom name="palm_pad0" class="palm_pad" pos="0.013 0.03375 0.060" size="0.002 0.0105 0.035"/>
      <site name="palm0" class="loadcell" pos="0.013 0.03375 0.060" size="0.0035 0.0112 0.0362"/>
      <geom name="palm_pad1" class="palm_pad" pos="0.013 0.01125 0.060" size="0.002 0.0105 0.035"/>
      <site name="palm1" class="loadcell" pos="0.013 0.01125 0.060" size="0.0035 0.0112 0.0362"/>
      <geom name="palm_pad2" class="palm_pad" pos="0.013 -0.01125 0.060" size="0.002 0.0105 0.035"/>
      <site name="palm2" class="loadcell" pos="0.013 -0.01125 0.060" size="0.0035 0.0112 0.0362"/>
      <geom name="palm_pad3" class="palm_pad" pos="0.013 -0.03375 0.060" size="0.002 0.0105 0.035"/>
      <site name="palm3" class="loadcell" pos="0.013 -0.03375 0.060" size="0.0035 0.0112 0.0362"/>

      <body name="index_1" pos="0.004 0.03375 0.100">
        <joint name="index_mcp" class="finger_joint"/>
        <geom name="index_1" class="phalanx" fromto="0 0 0 0 0 0.045"/>
        <site name="index_s1" pos="0.0085 0 0.012"/>
        <site name="index_s1b" pos="0.0085 0 0.039"/>
        <body name="index_2" pos="0 0 0.045">
          <joint name="index_pip" class="finger_joint"/>
          <geom name="index_2" class="phalanx" fromto="0 0 0 0 0 0.03"/>
          <site name="index_s2" pos="0.0085 0 0.008"/>
          <site name="index_s2b" pos="0.0085 0 0.024999999999999998"/>
          <body name="index_3" pos="0 0 0.03">
            <joint name="index_dip" class="finger_joint"/>
            <geom name="index_pad" class="pad" fromto="0 0 0 0 0 0.024"/>
            <site name="index_s3" pos="0.0085 0 0.010"/>
            <site name="index_tip" class="loadcell" pos="0 0 0.012" size="0.0105 0.0105 0.0225"/>
          </body>
        </body>
      </body>
      <body name="middle_1" pos="0.004 0.01125 0.100">
        <joint name="middle_mcp" class="finger_joint"/>
        <geom name="middle_1" class="phalanx" fromto="0 0 0 0 0 0.045"/>
        <site name="middle_s1" pos="0.0085 0 0.012"/>
        <site name="middle_s1b" pos="0.0085 0 0.039"/>
        <body name="middle_2" pos="0 0 0.045">
          <joint name="middle_pip" class="finger_joint"/>
          <geom name="middle_2" class="phalanx" fromto="0 0 0 0 0 0.03"/>
          <site name="middle_s2" pos="0.0085 0 0.008"/>
          <site name="middle_s2b" pos="0.0085 0 0.024999999999999998"/>
          <body name="middle_3" pos="0 0 0.03">
            <joint name="middle_dip" class="finger_joint"/>
            <geom name="middle_pad" class="pad" fromto="0 0 0 0 0 0.024"/>
            <site name="middle_s3" pos="0.0085 0 0.010"/>
            <site name="middle_tip" class="loadcell" pos="0 0 0.012" size="0.0105 0.0105 0.0225"/>
          </body>
        </body>
      </body>
      <body name="ring_1" pos="0.004 -0.01125 0.100">
        <joint name="ring_mcp" class="finger_joint"/>
        <geom name="ring_1" class="phalanx" fromto="0 0 0 0 0 0.045"/>
        <site name="ring_s1" pos="0.0085 0 0.012"/>
        <site name="ring_s1b" pos="0.0085 0 0.039"/>
        <body name="ring_2" pos="0 0 0.045">
          <joint name="ring_pip" class="finger_joint"/>
          <geom name="ring_2" class="phalanx" fromto="0 0 0 0 0 0.03"/>
          <site name="ring_s2" pos="0.0085 0 0.008"/>
          <site name="ring_s2b" pos="0.0085 0 0.024999999999999998"/>
          <body name="ring_3" pos="0 0 0.03">
            <joint name="ring_dip" class="finger_joint"/>
            <geom name="ring_pad" class="pad" fromto="0 0 0 0 0 0.024"/>
            <site name="ring_s3" pos="0.0085 0 0.010"/>
            <site name="ring_tip" class="loadcell" pos="0 0 0.012" size="0.0105 0.0105 0.0225"/>
          </body>
        </body>
      </body>
      <body name="little_1" pos="0.004 -0.03375 0.100">
        <joint name="little_mcp" class="finger_joint"/>
        <geom name="little_1" class="phalanx" fromto="0 0 0 0 0 0.045"/>
        <site name="little_s1" pos="0.0085 0 0.012"/>
        <site name="little_s1b" pos="0.0085 0 0.039"/>
        <body name="little_2" pos="0 0 0.045">
          <joint name="little_pip" class="finger_joint"/>
          <geom name="little_2" class="phalanx" fromto="0 0 0 0 0 0.03"/>
          <site name="little_s2" pos="0.0085 0 0.008"/>
          <site name="little_s2b" pos="0.0085 0 0.024999999999999998"/>
          <body name="little_3" pos="0 0 0.03">
            <joint name="little_dip" class="finger_joint"/>
            <geom name="little_pad" class="pad" fromto="0 0 0 0 0 0.024"/>
            <site name="little_s3" pos="0.0085 0 0.010"/>
            <site name="little_tip" class="loadcell" pos="0 0 0.012" size="0.0105 0.0105 0.0225"/>
          </body>
        </body>
      </body>
      <body name="thumb_0" pos="0.012 0.0 0.018">
        <joint name="thumb_opp" type="hinge" axis="0 0 1" range="-30 45" stiffness="0.04" springref="-20" damping="0.01" armature="0.0002"/>
        <geom name="thumb_0" class="phalanx" fromto="0 0 0 0.020 0 0"/>
        <site name="thumb_so" pos="0.012 -0.010 0"/>
        <body name="thumb_1" pos="0.020 0 0">
          <joint name="thumb_mcp" type="hinge" axis="0 -1 0" range="0 80" stiffness="0.04" springref="-20" damping="0.01" armature="0.0002"/>
          <geom name="thumb_1" class="phalanx" fromto="0 0 0 0.035 0 0"/>
          <site name="thumb_s1" pos="0.010 0 0.0085"/>
          <site name="thumb_s1b" pos="0.030 0 0.0085"/>
          <body name="thumb_2" pos="0.035 0 0">
            <joint name="thumb_ip" type="hinge" axis="0 -1 0" range="0 80" stiffness="0.03" springref="-20" damping="0.01" armature="0.0002"/>
            <geom name="thumb_pad" class="pad" fromto="0 0 0 0.026 0 0"/>
            <site name="thumb_s2" pos="0.010 0 0.0085"/>
            <site name="thumb_tip" class="loadcell" pos="0.013 0 0" size="0.0235 0.0105 0.0105"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <!-- the compliant wrist: the arm drags the hand, impacts push back -->
    <weld name="wrist_weld" body1="arm" body2="hand" solref="0.02 1" solimp="0.9 0.95 0.001"/>
  </equality>

  <tendon>
    <spatial name="m1" width="0.001" rgba="0.2 0.3 0.9 1">
      <pulley divisor="2"/>
      <site site="m1_anchor"/>
      <site site="index_s0"/>
      <site site="index_s1"/>
      <site site="index_s1b"/>
      <site site="index_s2"/>
      <site site="index_s2b"/>
      <site site="index_s3"/>
      <pulley divisor="2"/>
      <site site="m1_anchor"/>
      <site site="middle_s0"/>
      <site site="middle_s1"/>
      <site site="middle_s1b"/>
      <site site="middle_s2"/>
      <site site="middle_s2b"/>
      <site site="middle_s3"/>
    </spatial>
    <spatial name="m2" width="0.001" rgba="0.2 0.3 0.9 1">
      <pulley divisor="2"/>
      <site site="m2_anchor"/>
      <site site="ring_s0"/>
      <site site="ring_s1"/>
      <site site="ring_s1b"/>
      <site site="ring_s2"/>
      <site site="ring_s2b"/>
      <site site="ring_s3"/>
      <pulley divisor="2"/>
      <site site="m2_anchor"/>
      <site site="little_s0"/>
      <site site="little_s1"/>
      <site site="little_s1b"/>
      <site site="little_s2"/>
      <site site="little_s2b"/>
      <site site="little_s3"/>
    </spatial>
    <spatial name="m3" width="0.001" rgba="0.2 0.3 0.9 1">
      <site site="m3_anchor"/>
      <site site="thumb_s1"/>
      <site site="thumb_s1b"/>
      <site site="thumb_s2"/>
    </spatial>
    <spatial name="m4" width="0.001" rgba="0.2 0.3 0.9 1">
      <site site="m4_anchor"/>
      <site site="thumb_so"/>
    </spatial>
  </tendon>

  <actuator>
    <position name="m1" class="muscle" tendon="m1" ctrlrange="0.080 0.220"/>
    <position name="m2" class="muscle" tendon="m2" ctrlrange="0.080 0.220"/>
    <position name="m3" class="muscle" tendon="m3" ctrlrange="0.020 0.120"/>
    <position name="m4" class="muscle" tendon="m4" ctrlrange="0.002 0.060"/>
  </actuator>

  <sensor>
    <tendonpos name="l_m1" tendon="m1"/> <tendonpos name="l_m2" tendon="m2"/>
    <tendonpos name="l_m3" tendon="m3"/> <tendonpos name="l_m4" tendon="m4"/>
    <tendonvel name="ldot_m1" tendon="m1"/> <tendonvel name="ldot_m2" tendon="m2"/>
    <tendonvel name="ldot_m3" tendon="m3"/> <tendonvel name="ldot_m4" tendon="m4"/>
    <actuatorfrc name="F_m1" actuator="m1"/> <actuatorfrc name="F_m2" actuator="m2"/>
    <actuatorfrc name="F_m3" actuator="m3"/> <actuatorfrc name="F_m4" actuator="m4"/>
    <touch name="C_index" site="index_tip"/> <touch name="C_middle" site="middle_tip"/>
    <touch name="C_ring" site="ring_tip"/> <touch name="C_little" site="little_tip"/>
    <touch name="C_thumb" site="thumb_tip"/>
    <touch name="C_palm0" site="palm0"/> <touch name="C_palm1" site="palm1"/>
    <touch name="C_palm2" site="palm2"/> <touch name="C_palm3" site="palm3"/>
  </sensor>
</mujoco>
