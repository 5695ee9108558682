<!-- Lever sliding: a rail on the table; the lever knob (procedural) slides along it towards the wrist (+y). -->
<mujoco model="lever">
  <include file="common.xml"/>
  <worldbody>
    <body name="object" pos="0 -0.12 0">
      <geom name="rail" type="box" size="0.012 0.14 0.008" pos="0 0.08 0.008" material="fixture"/>
      <body name="object/part" pos="0 0 0.016">
        <!-- A slider on a rail with a friction brake: friction loss 0.5 N (stiff, 5 ms) and damping 2 N s/m, so a
             tap moves it millimetres and 0.15 m take a sustained push. -->
        <joint name="object/joint" type="slide" axis="0 1 0" range="-0.02 0.25" damping="2" frictionloss="0.5" solreffriction="0.005 1" armature="0.002"/>
        <geom name="carriage" type="box" size="0.018 0.02 0.004" pos="0 0 0.004" material="fixture" mass="0.02"/>
      </body>
    </body>
  </worldbody>
</mujoco>
