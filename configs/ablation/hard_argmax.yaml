# Hard argmax selection, no diversity term.
name: hard_argmax
suffix: "-hard"
beta_act: 1.0
beta_prog: 1.0
beta_end: 1.0
lambda_rl: 1.0
lambda_div: 0.0
aggregation: hard
