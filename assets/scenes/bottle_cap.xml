<!-- Bottle cap turning: a fixed bottle; the cap (procedural, added by vtpolicy.envs.tasks) turns on a hinge. -->
<mujoco model="bottle_cap">
  <include file="common.xml"/>
  <worldbody>
    <body name="object" pos="0 -0.1 0">
      <geom name="bottle" type="cylinder" size="0.04 0.05" pos="0 0 0.05" material="fixture"/>
      <geom name="neck" type="cylinder" size="0.018 0.006" pos="0 0 0.106" material="fixture"/>
      <body name="object/part" pos="0 0 0.112">
        <!-- A real cap's thread resists: friction loss 0.06 N m (about 2.7 N at the rim of the 22 mm cap) with a
             stiff friction constraint (solreffriction 5 ms; the default 20 ms let a flicked cap coast) and
             damping; the armature stays near the cap's own inertia (a large one kept a flicked cap spinning). -->
        <joint name="object/joint" type="hinge" axis="0 0 1" damping="0.003" frictionloss="0.06" solreffriction="0.005 1" armature="0.00001"/>
      </body>
    </body>
  </worldbody>
</mujoco>
