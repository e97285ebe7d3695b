# w/o reward: behaviour cloning (+ diversity) only.
name: bc_only
suffix: "-bconly"
beta_act: 1.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 0.0
lambda_div: 0.05
aggregation: soft
