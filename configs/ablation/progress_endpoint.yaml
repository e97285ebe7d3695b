# Progress + endpoint rewards.
name: progress_endpoint
suffix: "-rprogend"
beta_act: 0.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.05
aggregation: soft
