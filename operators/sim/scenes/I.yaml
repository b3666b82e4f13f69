# I configuration: two rows of tables line a straight corridor through a 6 m x 3 m area.
# The robot drives a counter-clockwise loop around the area (about 21 m), camera on its left.
name: I
room: [-2.0, -2.0, 8.0, 5.0]      # inner faces of the walls: x0 y0 x1 y1 (metres)
wall_height: 2.8
area: [0.0, 0.0, 6.0, 3.0]        # where people walk
tables:                           # 2.50 x 0.60 m, 0.70 m high unless given
  - {center: [1.75, 0.6]}
  - {center: [4.25, 0.6]}
  - {center: [1.75, 2.4]}
  - {center: [4.25, 2.4]}
objects:
  - {kind: cabinet, center: [5.75, 0.6], size: [0.5, 0.6, 1.9]}
corridors:                        # centre lines of the free corridor the tables form
  - [[0.0, 1.5], [6.0, 1.5]]
corridor_width: 1.2
robot:
  path: [[-0.9, -0.9], [6.9, -0.9], [6.9, 3.9], [-0.9, 3.9]]
  corner_radius: 2.4
  speed: 0.365                    # 1.04 laps of 21.1 m in 60 s: the end overlaps the start
  start: 0.5
duration_s: 60
