# Single-path latent refinement: M = 1, K > 0.
name: latent_cot
train_budget: [3, 1]
inference_budget: [5, 1]
