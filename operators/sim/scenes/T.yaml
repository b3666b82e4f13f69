# T configuration: a corridor along the area with a branch to the north between two tables.
name: T
room: [-2.0, -2.0, 8.0, 5.0]
wall_height: 2.8
area: [0.0, 0.0, 6.0, 3.0]
tables:
  - {center: [1.75, 0.3]}
  - {center: [4.25, 0.3]}
  - {center: [1.25, 2.1]}
  - {center: [4.75, 2.1]}
objects:
  - {kind: cabinet, center: [5.75, 2.75], size: [0.5, 0.5, 1.8]}
corridors:
  - [[0.0, 1.2], [6.0, 1.2]]
  - [[3.0, 1.2], [3.0, 3.0]]
corridor_width: 1.0
robot:
  path: [[-0.9, -0.9], [6.9, -0.9], [6.9, 3.9], [-0.9, 3.9]]
  corner_radius: 2.4
  speed: 0.365
  start: 0.5
duration_s: 60
