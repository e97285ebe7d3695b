# A LIBERO-style language-conditioned suite this project can run anywhere (issue 10): one pixel
# policy for six ManiSkill tasks with motion-planned demos, told apart by the instruction.
# Read by scripts/maniskill_suite.py (not a `mpcot train` config group).
#   nice .venv/bin/python scripts/maniskill_suite.py --suite maniskill6
name: maniskill6
tasks: [PickCube, PushCube, PullCube, StackCube, LiftPegUpright, PlaceSphere]
# one action space for every task: 6-D delta end-effector pose + gripper (the planner's
# pd_joint_pos actions converted by ManiSkill's replay conversion)
control_mode: pd_ee_delta_pose
demos: 100
image_size: 64
# each task's rgb-mode state (qpos, qvel, TCP pose, the task's non-visual inputs) differs in
# width: policy.state_pad zero-pads the narrower ones (the leading entries line up)
state_pad: true
