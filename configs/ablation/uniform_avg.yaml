# Uniform path averaging, no diversity term.
name: uniform_avg
suffix: "-uniform"
beta_act: 1.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.0
aggregation: uniform
