# Multi-path latent CoT (Table I): train with (3, 2), deploy with (5, 4); any (K, M) at test time.
name: mpcot
train_budget: [3, 2]
inference_budget: [5, 4]
