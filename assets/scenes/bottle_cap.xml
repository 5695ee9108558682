<!-- Bottle cap turning: a fixed bottle; the cap (procedural, added by vtpolicy.envs.tasks) turns on a hinge. -->
<mujoco model="bottle_cap">
  <include file="common.xml"/>
  <worldbody>
    <body name="object" pos="0 -0.1 0">
      <geom name="bottle" type="cylinder" size="0.04 0.05" pos="0 0 0.05" material="fixture"/>
      <geom name="neck" type="cylinder" size="0.018 0.006" pos="0 0 0.106" material="fixture"/>
      <body name="object/part" pos="0 0 0.112">
        <joint name="object/joint" type="hinge" axis="0 0 1" damping="0.002" frictionloss="0.003" armature="0.0002"/>
      </body>
    </body>
  </worldbody>
</mujoco>
