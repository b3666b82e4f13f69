# L configuration: a corridor enters from the west, turns north and leaves through the north edge.
name: L
room: [-2.0, -2.0, 8.0, 5.0]
wall_height: 2.8
area: [0.0, 0.0, 6.0, 3.0]
tables:
  - {center: [1.75, 0.3]}
  - {center: [4.25, 0.3]}
  - {center: [2.35, 2.1]}
  - {center: [5.1, 1.85], yaw_deg: 90}
objects:
  - {kind: cabinet, center: [0.55, 2.1], size: [1.0, 0.5, 1.6]}
corridors:
  - [[0.0, 1.2], [4.2, 1.2], [4.2, 3.0]]
corridor_width: 1.2
robot:
  path: [[-0.9, -0.9], [6.9, -0.9], [6.9, 3.9], [-0.9, 3.9]]
  corner_radius: 2.4
  speed: 0.365
  start: 0.5
duration_s: 60
