# LiftPegUpright: Lift a lying peg upright.
# control_mode mirrors the task registry (mpcot_rl.envs.tasks) and ManiSkill's baselines.
name: LiftPegUpright
obs_mode: state
control_mode: pd_ee_delta_pose
num_demos: 100
action_interface: relative_ee      # C_h(a) = cumulative sum of relative actions
# The behaviour-cloning recipe, chosen on validation seeds 5000-5029 (scripts/headroom_recipes.py,
# docs/results/headroom_recipes.md): the raw ManiSkill state (no task-relative feature set exists
# for this task), change since the previous step, input noise and z-scored actions as for
# StackCube; the L1 head (11/30 validation successes at its best step against 6/30 for the flow
# head). The comparison in docs/results/validated_selection_LiftPegUpright-100.md trains
# 6000 steps (optim.steps=6000 optim.decay_steps=6000) and keeps the best validation checkpoint.
state_history: true
input_noise: 0.1
normalization: mean_std
