# The default graph: the paper's method end to end on the built-in synthetic I scene, with no oracle
# inside the loop: trailflow's own monocular SLAM (MonoSlam) and the learned detector.
#
#   onboard:  camera --frames--> detect --humans--> track
#             camera --frames--> slam (MonoSlam) <--humans-- detect;  camera --odometry--> slam
#   base:     track --tracks--> pfh, ho3
#             slam --keyframes, map_points, pose_graph--> sfm, pfh, ho3, fusion   (pose: pfh, ho3)
#             sfm --evidence--> fusion <--evidence-- pfh;  ho3 --verdicts--> fusion
#             fusion --maps--> evaluate <--truth_map, truth-- camera;  slam --keyframes, pose--> evaluate
#   ROS 2:    fusion/maps, slam/pose, camera/frames, track/tracks --> ros2 (Ros2Bridge): /map, /camera_pose,
#             /tf, /camera/image_raw/compressed, /tracked_people on rmw_zenoh keys (docs/ros2.md)
#
# Run it: `make demo` is `trailflow run dataflow.yaml` (every operator on this machine). Split it as
# deployed with `trailflow up dataflow.yaml --machine onboard` on the robot and `--machine base` on
# the base station: each starts its machine's Zenoh router and operators, and base's router connects
# to onboard's by the endpoint under `machines:` (set it to the robot's address; deploy/README.md).
# Move an operator by changing its `machine:`.
#
# Change it without editing it (every command that reads this file takes these; docs/dataflow.md):
#   ablate a module (the paper's Table I):  --disable sfm | pfh | ho3   (the fusion fuses what is enabled)
#   swap an operator for a class with the same ports:  --swap detect=module:Class
#   HOG instead of YOLOX-Nano:  --set detect.params.backend=hog
#   another scene, a shorter run:  --set camera.params.scene=L --set camera.params.duration_s=20
#   a MonoSlam param (docs/slam.md lists them):  --set slam.params.KEY=VALUE;  monocular only: the
#     `odometry` input is optional, remove it
#   concurrent runs on one Zenoh network:  --namespace NS
#   no ROS 2 topics:  --disable ros2;  the ROS 2 nodes' own router:  --set ros2.params.router=tcp/HOST:7447
#   all seven combinations over scenes and seeds:  trailflow ablate dataflow.yaml (docs/ablation.md)
#
# The upper reference: dataflow-oracle.yaml is this graph on the sim's truth (OracleSlam, the
# oracle detector); `trailflow ablate dataflow.yaml --variant real= --variant oracle=dataflow-oracle.yaml`
# scores both in one table, with each run's ratio to the reference (docs/ablation.md).
# SLAM: MonoSlam's world is anchored at its first keyframe, so the evaluator brings the maps into
# the truth's frame by matching SLAM's keyframes to the camera's true poses (`align: trajectory`,
# docs/map_quality.md); the camera publishes those in the truth map's frame (`truth_frame: anchor`).
# SLAM drops no frame (a blocking input) and each frame waits for its people masks
# (`wait_for_humans`: no feature on a person), so on a loaded machine frames queue and the run takes
# longer than the scene.
# Links: what crosses to the base station or feeds a map is `recover: true` (lossless through a Wi-Fi
# cut or a restart: the producer keeps its history and the consumer re-fetches what it missed; a
# restarted mapper or fusion rebuilds its map from it). A stream whose every message is the whole state
# (SfM's trusted ids, the maps, SLAM's pose-graph events) keeps `history: 16`: the producer's cache holds
# history x message size in memory, and what a longer cut missed is read from its log on disk. SLAM's
# keyframes and map points keep `history: 64` (minutes of keyframes: the default 1000, of up to ~60 KB
# each, kept growing through the first 40 minutes of a soak). Frames
# are lossy for the detector: it takes the newest and the tracker bridges the gaps.
name: trailflow
namespace: trailflow
description: Traversability of occluded floor from people walking (SfM + PfH + HO3, fused)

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
    params: {scene: I, seed: 0, realtime: true, cache: true, truth_frame: anchor}

  - id: slam
    uses: operators.slam:MonoSlam
    machine: onboard
    params: {camera_height: 0.85, out_dir: out/demo/slam, wait_for_humans: true}
    inputs:
      frames: {source: camera/frames, queue_size: 64, queue_policy: block}   # SLAM drops no frame
      humans: {source: detect/humans, queue_size: 64}     # people's masks: no map points on them
      odometry: {source: camera/odometry, queue_size: 64}   # the sim's wheel odometry

  - id: detect
    uses: operators.perception.detect:HumanDetector
    machine: onboard
    # YOLOX-Nano, masks by selfie segmentation of each person's crop: `trailflow models pull
    # yolox-nano selfie-segmentation`; without them HOG (boxes only) stands in, with a warning
    inputs:
      frames: {source: camera/frames, queue_size: 1}   # the newest frame; the tracker bridges the gaps

  # no pose: SLAM waits for these same detections (wait_for_humans), so its pose of a frame comes
  # after them and the tracker would use one only when it lags (timing decides); on the sim, poses
  # do not help it (I level, L and T lower: benchmarks/results/tracking.json, "trailflow + pose")
  - id: track
    uses: operators.perception.track:HumanTracker
    machine: onboard
    inputs:
      humans: {source: detect/humans, queue_size: 16, queue_policy: block}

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
    # MonoSlam's points on edges parallel to the motion have wrong depths and make false obstacles
    # beside the furniture: trust only points seen by 6 keyframes, in dense cells (chosen on random
    # layouts s2-s5 with benchmarks/fusion_search.py; docs/method.md)
    params: {min_observations: 6, min_points: 3, min_support: 12}
    restart: {policy: on-failure, max_restarts: 3}   # inputs recover: the state is rebuilt
    inputs:
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}
      map_points: {source: slam/map_points, queue_size: 64, recover: {history: 64}}
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}

  - id: pfh
    uses: operators.mapping.pfh:PfhMapper
    machine: base
    params: {footprint: 0.6}   # a walking body's width, wider than its feet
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
    params: {out_dir: out/demo/maps}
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
             align: trajectory, out_dir: out/demo/scores}
    inputs:
      maps: {source: fusion/maps, queue_size: 32, recover: {history: 16}}
      truth: {source: camera/truth_map, queue_size: 2, recover: true}
      keyframes: {source: slam/keyframes, queue_size: 64, recover: {history: 64}}   # SLAM's frame -> the truth's
      pose_graph: {source: slam/pose_graph, queue_size: 8, recover: {history: 16}}
      true_pose: {source: camera/truth, queue_size: 256}
      pose: {source: slam/pose, queue_size: 256}   # SLAM's per-frame states: a run that lost tracking is told
