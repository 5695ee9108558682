<!-- In-hand reorientation: a free object (procedural) dropped into the palm-up hand. The table is far below. -->
<mujoco model="inhand_reorient">
  <include file="common.xml"/>
  <worldbody>
  </worldbody>
</mujoco>
