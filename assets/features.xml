<!-- The 6 primitive tactile features of the composite objects, each at its socket's origin (x, y centred,
     z = 0 the base plate's top). Footprints <= 10 x 10 cm; tops 1.5-4 cm, all different. Only boxes,
     spheres and capsules: the geoms MJX collides with a box pad and ray-casts fast. -->
<mujoco model="hapticjax_features">
  <compiler angle="degree"/>
  <worldbody>
    <!-- 0 plate: a 7 x 7 cm slab, top 2 cm -->
    <body name="plate">
      <geom type="box" size="0.035 0.035 0.01" pos="0 0 0.01"/>
    </body>
    <!-- 1 dome: a spherical cap of radius 5 cm, top 3.5 cm, rim diameter 9.5 cm -->
    <body name="dome">
      <geom type="sphere" size="0.05" pos="0 0 -0.015"/>
    </body>
    <!-- 2 ridge: one capsule along y, radius 1.25 cm, 8.5 cm long, top 2.5 cm -->
    <body name="ridge">
      <geom type="capsule" size="0.0125 0.03" pos="0 0 0.0125" euler="90 0 0"/>
    </body>
    <!-- 3 cross: two 8 x 2 cm bars crossing, top 3 cm -->
    <body name="cross">
      <geom type="box" size="0.04 0.01 0.015" pos="0 0 0.015"/>
      <geom type="box" size="0.01 0.04 0.015" pos="0 0 0.015"/>
    </body>
    <!-- 4 bars: two parallel capsules along y, 5 cm apart, radius 7.5 mm, top 1.5 cm -->
    <body name="bars">
      <geom type="capsule" size="0.0075 0.03" pos="-0.025 0 0.0075" euler="90 0 0"/>
      <geom type="capsule" size="0.0075 0.03" pos="0.025 0 0.0075" euler="90 0 0"/>
    </body>
    <!-- 5 bumps: a 2 x 2 grid of spheres of radius 2 cm, 5 cm apart, top 4 cm -->
    <body name="bumps">
      <geom type="sphere" size="0.02" pos="-0.025 -0.025 0.02"/>
      <geom type="sphere" size="0.02" pos="0.025 -0.025 0.02"/>
      <geom type="sphere" size="0.02" pos="-0.025 0.025 0.02"/>
      <geom type="sphere" size="0.02" pos="0.025 0.025 0.02"/>
    </body>
  </worldbody>
</mujoco>
