# Action + progress rewards.
name: action_progress
suffix: "-ractprog"
beta_act: 1.0
beta_prog: 1.0
beta_end: 0.0
lambda_rl: 1.0
lambda_div: 0.05
aggregation: soft
