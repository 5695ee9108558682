<!-- Tabletop reorientation: a free object (procedural, added by vtpolicy.envs.tasks) under a palm-down hand. -->
<mujoco model="tabletop_reorient">
  <include file="common.xml"/>
  <worldbody>
  </worldbody>
</mujoco>
