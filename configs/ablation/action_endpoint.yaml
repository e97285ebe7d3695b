# Action + endpoint rewards.
name: action_endpoint
suffix: "-ractend"
beta_act: 1.0
beta_prog: 0.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.05
aggregation: soft
