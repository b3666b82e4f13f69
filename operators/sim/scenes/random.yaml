# Randomised layout: table count and placement, clutter and posters all come from the seed.
name: random
room: [-2.0, -2.0, 8.0, 5.0]
wall_height: 2.8
area: [0.0, 0.0, 6.0, 3.0]
layout: random
random_tables: {count: [3, 6]}
robot:
  path: [[-0.9, -0.9], [6.9, -0.9], [6.9, 3.9], [-0.9, 3.9]]
  corner_radius: 2.4
  speed: 0.365
  start: 0.5
duration_s: 60
