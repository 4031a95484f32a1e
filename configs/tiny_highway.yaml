# The embedded demo (`rbencore-nav demo`): the driving miniature's world at a small size (24 episodes, one training
# seed) and a tiny Qwen3-VL on CPU, <= 10 minutes on 2 cores (docs/miniature.md; the full miniature is
# configs/miniature_highway.yaml).
# The tiny base is language-pretrained on the training demonstrations' plain texts (pretrain:, cached), standing in
# for a pretrained VLM; every stage then starts from it with a fresh LoRA adapter. The warm start gets its own step
# budget (warmstart.steps: it learns prior and posterior from M traces per demonstration); bootstrap and the trained
# baselines share train.max_steps at the same batch size (no time budget, so the run is deterministic).
name: demo_highway
seed: 0
data:
  domain: driving
  source: highway
  highway_episodes: 24
  highway_steps: 20
  highway_seed: 0
  highway_dev_fraction: 0.25
  eval_split: dev
  action_format: cv_offset
  max_train: 0
  max_val: 0
model:
  tiny_hidden: 64
  tiny_layers: 2
  tiny_heads: 2
  tiny_vocab: 1024
  tiny_tag_tokens: true
  lora_r: 32
  lora_alpha: 64
  train_embeddings: true   # the tiny base never saw the tags: its embeddings and head train in full (never vision)
  min_pixels: 1024
  max_pixels: 4096
pretrain: {steps: 500, batch_size: 16, lr: 3.0e-3, block_size: 256, paired_primitives: [Mission Goal, Driving Plan]}
warmstart: {d: 0.5, m: 4, shuffle: false, steps: 1000}
train: {epochs: 100, max_steps: 600, lr: 5.0e-3, batch_size: 8, warmup_steps: 0.05, group_by_length: false, time_budget_s: 0}
refine: {k: 8, temperature: 1.0, max_new_tokens: 192, batch_size: 32, weighting: joint, malformed: keep}
predict: {max_new_tokens: 320, batch_size: 32, action_forcing: true}
closed_loop: {episodes: 3, duration_s: 8}
baselines: [noreason, all, random, all_noreason, zeroshot]
