# PickCubeObstacle: PickCube with a fixed box between the gripper's start and the cube
# (mpcot_rl.envs.obstacle). The expert passes the box on either side (`mpcot demos
# --grasp-modes 2`: a per-seed coin flip between the left and the right route); the average of
# the two routes runs into the box. PickCube's 42-D state and its recipe otherwise.
name: PickCubeObstacle
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
state_features: pickcube_relative
state_history: true
input_noise: 0.1
trim_after_success: null
normalization: mean_std
