# StackCubeObstacle: StackCube with a fixed box in front of the red cube and the green cube
# behind it (mpcot_rl.envs.obstacle). The expert passes the box on either side (`mpcot demos
# --grasp-modes 2`), grasps the red cube and stacks it on the green one, away from the box; the
# average of the two routes runs into the box. StackCube's 48-D state and its recipe otherwise.
name: StackCubeObstacle
obs_mode: state
control_mode: pd_ee_delta_pos
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
state_features: stackcube_relative
state_history: true
input_noise: 0.1
trim_after_success: null
normalization: mean_std
