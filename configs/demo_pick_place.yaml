# python -m experiments.demo_pick_place key=value ...   (see experiments/demo_pick_place.py)
out: out/demo_pick_place   # output folder: summary.json + pile_<seed>/{video.gif, key_*.png, log.json}
objects: primitives        # object set (embedded primitives)
n_piles: 1                 # piles seed, seed+1, ... (full size: n_piles=10)
seed: 0
n_objects: 4               # objects per pile
target: auto               # class name of the target, or auto = the object with the most blockers
tool: i                    # suction tool: i | l
pile_x: 0.5                # m, pile centre in front of the robot
pile_y: 0.0
side_x: 0.2                # m, side container for the blockers (centre)
side_y: 0.5
side_half_size: [0.14, 0.17]  # m, inner half extents
box_x: 0.25                # m, box for the target
box_y: -0.48
box_half_size: [0.12, 0.12]
spare_x: 0.55              # m, low overflow tray for blockers when the side container is full
spare_y: 0.42
spare_half_size: [0.1, 0.08]
max_blocker_moves: 6
plan_timeout: 5.0          # s per RRT-Connect query
speed: 1.2                 # rad/s, fastest joint
n_candidates: 32           # grasp candidates per pick (IK batch)
video: true
width: 320                 # px, video / key frames
height: 240
fps: 10.0                  # video frames per simulated second
max_frames: 300            # frames kept in the GIF (subsampled)
grasp:                     # suction grasp score (skills.grasping.GraspConfig is the schema; see its module doc)
  min_normal_z: 0.5        # cos of the largest tilt of a grasp normal from vertical
  w_up: 1.0                # weight of the normal's z component
  w_center: 4.0            # 1/m, penalty on the xy distance from the object's centre of mass
  w_height: 2.0            # 1/m, reward for height on the object
  w_tilt_away: 0.5         # penalty on normals tilting away from the robot base
  n_samples: 1000          # surface samples per object before filtering
  diverse_dist: 0.02       # m: chosen candidates differ by at least this distance ...
  diverse_angle: 0.2617993877991494  # rad (15 deg): ... or this normal angle
