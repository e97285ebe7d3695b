# OpenVLA-OFT-style direct decoding: (K, M) = (0, 1) bypasses the reasoner (latent == context).
name: direct
train_budget: [0, 1]
inference_budget: [0, 1]
