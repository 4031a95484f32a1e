# `rbencore-nav demo --long`: more data, a bigger tiny model and 7.5x the training steps (estimated ~2 h on 2 cores).
# Still a random-init model on CPU: it shows the mechanism more clearly, not real driving.
name: demo_highway_long
seed: 0
data:
  domain: driving
  source: highway
  highway_episodes: 40
  highway_steps: 24
  highway_dev_fraction: 0.25
  max_train: 480
  max_val: 160
model:
  tiny_hidden: 128
  tiny_layers: 4
  tiny_vocab: 1024
  lora_r: 64
  lora_alpha: 128
  train_embeddings: true
  min_pixels: 1024
  max_pixels: 4096
warmstart: {d: 0.5, m: 4, shuffle: false}
train: {epochs: 100, max_steps: 1200, lr: 3.0e-3, batch_size: 16, time_budget_s: 0}
refine: {k: 16, temperature: 1.0, max_new_tokens: 320}
predict: {max_new_tokens: 512, batch_size: 16, action_forcing: true}
closed_loop: {episodes: 10, duration_s: 20}
baselines: [noreason, all, random, all_noreason, zeroshot]
