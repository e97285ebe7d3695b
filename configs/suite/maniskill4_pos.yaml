# The suite's four tasks whose motion-planned demos convert to pd_ee_delta_pos (issue 10): one
# pixel policy, told apart by the instruction (PushCube and PullCube share one scene: a cube and a
# goal region on the table, the goal on the far or the near side).
# Read by scripts/maniskill_suite.py (not a `mpcot train` config group).
#   nice .venv/bin/python scripts/maniskill_suite.py --suite maniskill4_pos
# Why this control mode: in pd_ee_delta_pose the planner's grasp turns the wrist to the cube's
# yaw (yaw action std 0.25 against 0.06 for x and y on PickCube), and a single-task rgb PickCube
# policy trained on maniskill6's pd_ee_delta_pose set reached 3 / 50 against 48-54 / 100 in
# pd_ee_delta_pos. In pd_ee_delta_pos the conversion keeps the TCP's orientation fixed; of the
# other planned tasks, LiftPegUpright (it must turn the peg) converted 0 of 12 seeds,
# PlaceSphere 1 of 24, StackPyramid 2 of 24, PullCubeTool 0 of 12, and the obstacle tasks'
# planner finds no path with the wrist camera's mount (probe, session 34).
name: maniskill4_pos
tasks: [PickCube, PushCube, PullCube, StackCube]
control_mode: pd_ee_delta_pos
demos: 100
image_size: 64
state_pad: true
