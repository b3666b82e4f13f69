# The method on a real robot: a camera and the wheel base on the observer robot's computer, the
# mappers and the fusion on the base station. dataflow.yaml is the same graph on the synthetic
# scene (sim camera, OracleSlam, and an evaluator that scores against the scene's truth).
#
#   camera -> slam (MonoSlam) <- base (wheel odometry)
#   camera -> detect -> track -> sfm, pfh, ho3 -> fusion -> out/robot/maps/fused.{yaml,pgm,png}
#
# Calibrate the camera (`trailflow calibrate /dev/video0 --board 9x6 --square 0.025 -o
# intrinsics.yaml`), set its calibration, the serial port and the machines' addresses, then deploy as
# deploy/README.md says (certificates, `trailflow deploy init|ship`, `trailflow up --machine`).
# A robot has no ground truth, so nothing scores the map live: score it afterwards against an
# annotated map with `trailflow eval --truth GT.yaml out/robot/maps/fused.yaml --map-pose X,Y,YAW_DEG`
# (where the robot started on that map: MonoSlam's frame is anchored there; docs/map_quality.md).
#
# Try it first on a recorded video, without the base (MonoSlam's odometry is optional):
#   trailflow run deploy/robot.yaml --disable base \
#       --set camera.params.source=run.mp4 --set camera.params.calibration=intrinsics.yaml
# (tests/runtime/deploy/test_robot_flow.py does that on a rendered clip of the synthetic I scene).
name: robot
namespace: robot
description: Traversability of occluded floor from people walking, on the robot

machines:
  onboard:
    listen: [tcp/0.0.0.0:7447]
    hosts: [robot.local]
    description: the observer robot's computer
  base:
    listen: [tcp/0.0.0.0:7448]
    connect: [tcp/robot.local:7447]   # the robot's address
    description: the base station

operators:
  # ---- onboard: camera, wheel base, SLAM, detection, tracking ----
  - id: camera
    uses: operators.perception.camera:Camera
    machine: onboard
    # a V4L2 device (0 or /dev/video0), a stream URL, a video or an image folder;
    # calibration: a YAML with fx, fy, cx, cy, width, height (dist); without it, hfov_deg
    params: {source: 0, width: 640, height: 480, fps: 30, calibration: null, hfov_deg: 70.0}
    restart: {policy: on-failure, max_restarts: 5}

  - id: base
    uses: operators.robot.serial_base:SerialBase
    machine: onboard
    params: {port: /dev/ttyUSB0, baud: 115200}   # ticks_per_m, wheel_base_m: your base's
    restart: {policy: on-failure, max_restarts: 5}

  - id: slam
    uses: operators.slam:MonoSlam
    machine: onboard
    # camera_height: the camera's height above the floor on its mount (metric scale comes from it)
    params: {camera_height: 0.85, out_dir: out/robot/slam, wait_for_humans: true}
    inputs:
      frames: {source: camera/frames, queue_size: 64, queue_policy: block}   # SLAM drops no frame
      humans: {source: detect/humans, queue_size: 64}      # people's masks: no map points on them
      odometry: {source: base/odometry, queue_size: 64}

  - id: detect
    uses: operators.perception.detect:HumanDetector
    machine: onboard
    # YOLOX-Nano with selfie masks: `trailflow models pull yolox-nano selfie-segmentation` on the
    # robot; without them HOG (boxes only) stands in, with a warning
    inputs:
      frames: {source: camera/frames, queue_size: 1}   # the newest frame; the tracker bridges the gaps

  - id: track   # no pose: SLAM waits for these detections, so its pose comes after them (dataflow.yaml)
    uses: operators.perception.track:HumanTracker
    machine: onboard
    inputs:
      humans: {source: detect/humans, queue_size: 16, queue_policy: block}

  # ---- base station: mappers and fusion; inputs recover through a Wi-Fi cut or a restart ----
  # (histories as in dataflow.yaml: 16 for whole-state streams, 64 for SLAM's keyframes and points)
  - id: sfm
    uses: operators.mapping.sfm:SfmMapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}
    inputs:
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: pfh
    uses: operators.mapping.pfh:PfhMapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}
    inputs:
      tracks: {source: track/tracks, queue_size: 64, recover: true}
      pose: {source: slam/pose, queue_size: 256, recover: true}
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: ho3
    uses: operators.mapping.ho3:Ho3Mapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}
    inputs:
      tracks: {source: track/tracks, queue_size: 64, recover: true}
      pose: {source: slam/pose, queue_size: 256, recover: true}
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: fusion
    uses: operators.mapping.fusion:TraversabilityFusion
    machine: base
    restart: {policy: on-failure, max_restarts: 3}
    params: {out_dir: out/robot/maps}
    inputs:
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}
      sfm: {source: sfm/evidence, queue_size: 16, recover: {history: 16}}
      pfh: {source: pfh/evidence, queue_size: 256, recover: true}
      ho3: {source: ho3/verdicts, queue_size: 256, recover: true}
