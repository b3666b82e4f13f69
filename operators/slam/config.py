"""Tunables of the SLAM system in one place (defaults after ORB-SLAM, adjusted for 640x480)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from operators.slam.features import OrbConfig
from operators.slam.floor import FloorConfig, ImageFloorConfig
from operators.slam.initializer import InitConfig
from operators.slam.people import PeopleConfig


@dataclass
class SlamConfig:
    orb: OrbConfig = field(default_factory=OrbConfig)
    init: InitConfig = field(default_factory=InitConfig)
    floor: FloorConfig = field(default_factory=FloorConfig)
    people: PeopleConfig = field(default_factory=PeopleConfig)  # no map point inside a person seen (people.py)
    camera_height: float = 0.85  # metres above the floor (the mount)
    camera_tilt_deg: float | None = None  # optical axis below the horizon (no roll), when known
    height_sigma: float = 0.03  # metres; soft prior on keyframe heights once the floor is known, 0 = off
    seed: int = 0
    # tracking
    search_radius_px: float = 15.0  # projection search with the motion-model prediction
    refine_radius_px: float = 4.0  # second, guided search after the first pose
    min_tracked: int = 20  # inliers below which the frame counts as lost
    reloc_min_inliers: int = 40  # place recognition
    recover_min_inliers: int = 30  # projection from the coasting motion model, right after a loss
    coast_frames: int = 15  # while lost, keep predicting with the last velocity this many frames
    coast_keyframes: bool = False  # while coasting without odometry, a keyframe placed by the motion model
    # while lost without odometry, a new part of the map from two views (Tracker._reinitialise;
    # opt-in: threaded T runs broke more often with it, docs/slam.md), placed by the mean step
    # between keyframes this many frames before the loss and this many frames apart
    reinitialise: bool = False
    restart_skip_frames: int = 15
    restart_step_frames: int = 45
    # a relocalisation farther from the last tracked pose than the robot drives in the time lost
    # (at max_speed, plus the margin) is a wrong place, not a jump; once metric; 0 = off
    max_speed: float = 1.5  # m/s
    reach_margin_m: float = 0.3
    # motion prior on tracked poses: sigma = ratio * per-frame motion + minimum (rad; map units)
    prior_rot_ratio: float = 1.0
    prior_rot_min: float = 0.01
    prior_trans_ratio: float = 0.3
    prior_trans_min: float = 0.002
    # ... with wheel odometry instead: it measures each step to ~2 %, so a tighter translation prior
    odometry_trans_ratio: float = 0.1
    odometry_trans_min: float = 0.001
    # plausible poses: the camera stays near its mount height; and near odometry's prediction
    track_height_sigma: float = 0.0  # metres: tracked poses held near the mount height; 0 = off
    max_height_error: float = float("inf")  # metres off the mount height: pose rejected (without odometry)
    odometry_gate_m: float = 0.1
    odometry_gate_ratio: float = 0.2  # ... plus this share of the distance since the last tracked frame
    odometry_kf_m: float = 0.15  # while lost: a keyframe placed by odometry every so many metres (or one by coasting)
    # odometry edges between consecutive keyframes (local BA, global BA, pose graph), once the map is
    # metric; sigmas from the sim's wheel errors (operators/sim/odometry.py: 1.5 % scale, 0.5 % per
    # step, 0.2 deg/m heading drift, 1 % of each turn), a little wider
    odometry_edges: bool = True
    odometry_sigma_ratio: float = 0.02  # translation: share of the distance driven between the two
    odometry_sigma_m: float = 0.005  # ... plus this
    odometry_sigma_rot_per_m: float = 0.006  # rotation (rad) per metre driven (0.35 deg/m)
    odometry_sigma_turn: float = 0.02  # ... plus this share of the turn
    odometry_sigma_rot: float = 0.003  # ... plus this (rad)
    local_keyframes: int = 20  # covisible keyframes whose points form the local map
    # keyframes
    kf_min_frames: int = 3
    kf_max_frames: int = 30
    kf_tracked_ratio: float = 0.85  # new keyframe when tracking fewer than this share of the reference's
    kf_max_queued: int = 2  # no new keyframe while this many wait for the back end
    # keyframe culling (ORB-SLAM's, mapping.cull_keyframes): a keyframe covisible with a new one goes
    # when this share of its points is seen by this many other keyframes at its pyramid level or
    # finer, and a keyframe of another pass (taken cull_pass_s apart; ids apart fail a slow pass,
    # whose keyframes are dense) stands this near (map units: metres once the floor is found),
    # looking the same way; cull_redundant 1 = off
    cull_redundant: float = 0.9
    cull_observers: int = 3
    cull_near: float = 0.15
    cull_near_deg: float = 15.0
    cull_pass_s: float = 10.0
    # threaded: the next frame waits (at most this many seconds) until the keyframe just asked for
    # is mapped (local BA, place recognition, the floor re-fit; not a loop's correction, nor the
    # vocabulary's training, which go on beside tracking), so that tracking goes on over the map
    # inline tracking would see; 0 = never (docs/slam.md, Scores, "Eleventh session")
    wait_for_mapping: float = 0.0
    # local mapping
    triangulation_neighbours: int = 10
    min_along_epipolar: float = 0.0  # share of a keypoint's gradient along the epipolar line (0.5: a corner); 0 = off
    ba_window: int = 10
    ba_fixed: int = 10
    ba_iterations: tuple[int, int] = (4, 6)
    # floor
    floor_refit_every: int = 10  # keyframes between floor re-fits
    floor_min_change: float = 0.005  # re-align when scale, tilt (rad) or offset (m) change more
    floor_max_jump: float = 0.1  # ... but a larger change needs twice the current floor's support
    # no floor among the points (a poorly textured road): the floor measured in image pairs
    # (floor.floor_from_images), a pair every image_floor_every_s, frames image_floor_gap_s apart
    image_floor: ImageFloorConfig = field(default_factory=ImageFloorConfig)
    image_floor_every_s: float = 0.2
    image_floor_gap_s: float = 0.1
    image_floor_pairs: int = 20  # the last so many measurements make the plane
    image_floor_min_pairs: int = 3
    # floor points as a scale cue in local and global BA, once the map is floor-aligned: the lowest
    # layer of each problem's points (floor.floor_layer) is held at z = 0 (Huber); with the cameras
    # at the mount height that fixes the scale of the window (docs/slam.md)
    floor_sigma: float = 0.02  # metres (docs/slam.md, "The floor prior"); 0 = off
    floor_band: float = 0.035  # the layer's band, share of the cameras' height above it (3 cm at 0.85 m)
    floor_min_points: int = 20  # fewer points in the lowest layer: no floor prior
    # loop closure
    vocabulary_words: int = 500
    vocabulary_first: int = 8  # keyframes before the first training; retrained when the map doubles
    vocabulary_last: int = 128  # no retraining beyond this many keyframes
    loop_min_keyframes: int = 12
    loop_consistency: int = 3
    loop_min_inliers: int = 40
    loop_max_drift: float = 0.1  # largest correction accepted, as a share of the path since the match
    loop_max_turn_deg: float = 15.0
    loop_min_path_m: float = 0.0  # driven since the matched keyframe (map units until the floor is found)
    global_ba: bool = True  # full bundle adjustment after each loop closure
    global_ba_iterations: tuple[int, int] = (5, 10)
    global_ba_fix_pair: bool = False  # fix keyframes 0 and 1 in global BA; False: only 0, when the floor prior is on

    def with_robot_priors(self) -> SlamConfig:
        """The wheeled robot's priors (MonoSlam ``robot_priors``): tracked poses held near the mount
        height (3 cm) and rejected 0.3 m off it, no points from edges along the epipolar line,
        no loop after less than 5 m of driving. They made L pass and I fail (docs/slam.md)."""
        return dataclasses.replace(
            self, track_height_sigma=0.03, max_height_error=0.3, min_along_epipolar=0.15, loop_min_path_m=5.0
        )
