<!-- Shared scene parts for every vtpolicy task: table, lights, materials, randomisation textures.
     Included by the task scenes; the Shadow Hand is attached at run time (vtpolicy.envs.hand). -->
<mujoco>
  <visual>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.1 0.1 0.1"/>
    <quality shadowsize="1024"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.8 0.85" rgb2="0.35 0.4 0.45" width="32" height="32"/>
    <texture name="table" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="256" height="256"/>
    <!-- Object textures the randomiser switches between (index 0 is the plain default). -->
    <texture name="obj_tex0" type="cube" builtin="flat" rgb1="1 1 1" rgb2="1 1 1" width="32" height="32"/>
    <texture name="obj_tex1" type="cube" builtin="checker" rgb1="1 1 1" rgb2="0.3 0.3 0.3" width="64" height="64"/>
    <texture name="obj_tex2" type="cube" builtin="gradient" rgb1="1 1 1" rgb2="0.2 0.2 0.2" width="64" height="64"/>
    <texture name="obj_tex3" type="cube" builtin="flat" mark="random" random="0.2" rgb1="1 1 1" markrgb="0.2 0.2 0.2" width="64" height="64"/>
    <material name="table" texture="table" texrepeat="8 8" specular="0.1"/>
    <material name="object" texture="obj_tex0" rgba="0.85 0.3 0.2 1" specular="0.3"/>
    <material name="fixture" rgba="0.7 0.72 0.75 1" specular="0.5"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.4 1.2" dir="-0.25 0.35 -1" directional="true" diffuse="0.7 0.7 0.7" castshadow="false"/>
    <geom name="table" type="plane" size="0.6 0.6 0.05" material="table" condim="3"/>
  </worldbody>
</mujoco>
