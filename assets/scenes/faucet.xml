<!-- Faucet screwing: a fixed pipe; the handle (procedural) turns on a vertical hinge. -->
<mujoco model="faucet">
  <include file="common.xml"/>
  <worldbody>
    <body name="object" pos="0 -0.1 0">
      <geom name="pipe" type="cylinder" size="0.015 0.045" pos="0 0 0.045" material="fixture"/>
      <geom name="spout" type="capsule" fromto="0 0 0.07 0 -0.07 0.07" size="0.01" material="fixture"/>
      <body name="object/part" pos="0 0 0.095">
        <joint name="object/joint" type="hinge" axis="0 0 1" damping="0.003" frictionloss="0.004" armature="0.0005"/>
        <geom name="stem" type="cylinder" size="0.008 0.006" material="fixture"/>
      </body>
    </body>
  </worldbody>
</mujoco>
