# The upper reference: the default graph (dataflow.yaml) with the sim's truth where the real
# pipeline has its perception: `OracleSlam` (SLAM's outputs made from the true camera poses and
# the scene's surfaces, with a monocular SLAM's errors, set below) and the oracle detector (the
# people's true boxes and masks). It measures the method without SLAM's and the detector's errors:
#   trailflow ablate dataflow-oracle.yaml --scenes I,L,T   (docs/ablation.md)
# and it is what the real pipeline's fused map is compared with (docs/method.md, Table I).
#
#   onboard:  camera --truth--> detect (oracle) --humans--> track <--pose-- slam (OracleSlam) <--truth-- camera
#   base:     as dataflow.yaml: track, slam --> sfm, pfh, ho3 --> fusion --> evaluate
#
# OracleSlam works in the truth map's frame, so the evaluator needs no alignment. Every override
# of dataflow.yaml applies here too (docs/dataflow.md); `trailflow up dataflow-oracle.yaml
# --machine onboard|base` splits it as deployed.
name: trailflow-oracle
namespace: trailflow
description: Traversability of occluded floor from people walking, on the sim's truth (the upper reference)

machines:
  onboard:
    listen: [tcp/0.0.0.0:7447]
    description: the observer robot's computer
  base:
    listen: [tcp/0.0.0.0:7448]
    connect: [tcp/127.0.0.1:7447]   # set to the robot's address when deployed
    description: the base station

operators:
  # ---- onboard: camera, SLAM, detection, tracking ----
  - id: camera
    uses: operators.sim:SimCamera
    machine: onboard
    params: {scene: I, seed: 0, realtime: true, cache: true}

  - id: slam
    uses: operators.slam:OracleSlam
    machine: onboard
    # errors of a monocular SLAM: sparse points, triangulation noise, 5 % badly placed points, jitter
    params: {scene: I, seed: 0, density: 20, point_noise_m: 0.03, outliers: 0.05, pose_noise_m: 0.01,
             pose_noise_deg: 0.2}
    inputs:
      truth: {source: camera/truth, queue_size: 64, queue_policy: block}   # SLAM drops no frame

  - id: detect
    uses: operators.perception.detect:HumanDetector
    machine: onboard
    params: {backend: oracle}   # the people's true boxes and masks
    inputs:
      frames: {source: camera/frames, queue_size: 1}   # the newest frame; the tracker bridges the gaps
      truth: {source: camera/truth, queue_size: 8}

  - id: track
    uses: operators.perception.track:HumanTracker
    machine: onboard
    inputs:
      humans: {source: detect/humans, queue_size: 16, queue_policy: block}
      pose: {source: slam/pose, queue_size: 64}

  # the graph as a ROS 2 node (no ROS install): Nav2 and RViz on rmw_zenoh see the fused map, the
  # camera pose, TF, frames and people; onboard, where the robot's ROS 2 runs and the frames are
  - id: ros2
    uses: operators.ros2:Ros2Bridge
    machine: onboard
    params: {image_rate_hz: 5}
    inputs:
      maps: {source: fusion/maps, queue_size: 8}
      pose: {source: slam/pose, queue_size: 8}
      frames: {source: camera/frames, queue_size: 1}
      tracks: {source: track/tracks, queue_size: 8}

  # ---- base station: mappers, fusion, evaluation ----
  - id: sfm
    uses: operators.mapping.sfm:SfmMapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    inputs:
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: pfh
    uses: operators.mapping.pfh:PfhMapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    inputs:
      tracks: {source: track/tracks, queue_size: 64, recover: true}
      pose: {source: slam/pose, queue_size: 256, recover: true}
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: ho3
    uses: operators.mapping.ho3:Ho3Mapper
    machine: base
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    inputs:
      tracks: {source: track/tracks, queue_size: 64, recover: true}
      pose: {source: slam/pose, queue_size: 256, recover: true}
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: fusion
    uses: operators.mapping.fusion:TraversabilityFusion
    machine: base
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    params: {out_dir: out/oracle/maps}
    inputs:
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}
      sfm: {source: sfm/evidence, queue_size: 16, recover: {history: 16}}
      pfh: {source: pfh/evidence, queue_size: 256, recover: true}
      ho3: {source: ho3/verdicts, queue_size: 256, recover: true}

  - id: evaluate
    uses: operators.evaluate:MapQuality
    machine: base
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    # conservative map users (unknown floor is an obstacle), a failure costs staying at the start,
    # users drawn in the area the observer surveyed: docs/map_quality.md
    params: {radius: 0.5, users: 100, seed: 0, unknown: untraversable, penalty: start, users_in: surveyed,
             out_dir: out/oracle/scores}
    inputs:
      maps: {source: fusion/maps, queue_size: 32, recover: {history: 16}}
      truth: {source: camera/truth_map, queue_size: 2, recover: true}
