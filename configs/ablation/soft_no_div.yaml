# Soft aggregation without the diversity regulariser.
name: soft_no_div
suffix: "-nodiv"
beta_act: 1.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.0
aggregation: soft
