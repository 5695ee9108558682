<!-- Faucet screwing: a fixed pipe; the handle (procedural) turns on a vertical hinge. -->
<mujoco model="faucet">
  <include file="common.xml"/>
  <worldbody>
    <body name="object" pos="0 -0.1 0">
      <geom name="pipe" type="cylinder" size="0.015 0.045" pos="0 0 0.045" material="fixture"/>
      <geom name="spout" type="capsule" fromto="0 0 0.07 0 -0.07 0.07" size="0.01" material="fixture"/>
      <body name="object/part" pos="0 0 0.095">
        <!-- A real valve resists: friction loss 0.05 N m (about 1.1 N at the end of a 45 mm spoke), stiff
             friction constraint (5 ms) and damping; armature near the handle's own inertia. -->
        <joint name="object/joint" type="hinge" axis="0 0 1" damping="0.005" frictionloss="0.05" solreffriction="0.005 1" armature="0.00002"/>
        <geom name="stem" type="cylinder" size="0.008 0.006" material="fixture"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <!-- the stem sits in the pipe: a bearing, not a collision. "object" is welded to the world, so MuJoCo's
         parent-child filter does not apply, and the 1 mm overlap locked the handle with ~1e15 N of contact -->
    <exclude body1="object" body2="object/part"/>
  </contact>
</mujoco>
