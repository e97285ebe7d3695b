# Full objective: soft aggregation, diversity, all three rewards.
name: full
suffix: ""
beta_act: 1.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.05
aggregation: soft
