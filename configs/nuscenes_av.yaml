# Paper setting: nuScenes autonomous driving (App. D, Table "Experimental Configuration Details").
# Qwen3-VL-4B-Instruct dense, front camera only, d = 0.5, M = 32 warmstart traces, K = 16 posterior samples,
# temperature 1.0, 30 epochs at global batch 32 (4 GPUs x 8). Values not given in the paper (lr, LoRA rank,
# pixel budget, token caps) are our choices and marked so.
name: nuscenes_av
seed: 0
data:
  domain: driving
  source: jsonl
  train: runs/nuscenes_train/demos.jsonl      # from `rbencore-nav convert nuscenes --split train ...`
  val: runs/nuscenes_val/demos.jsonl          # from `rbencore-nav convert nuscenes --split val_all ...`
  eval_gt: runs/nuscenes_val/eval_bundle      # or the reference data/metrics/ folder (needs --allow-pickle)
model:
  base_path: checkpoints/Qwen3-VL-4B-Instruct # a local checkpoint folder; nothing is downloaded
  lora_r: 16                                  # our choice
  lora_alpha: 32                              # our choice
  min_pixels: 200704                          # our choice: 448x448 minimum
  max_pixels: 1003520                         # our choice: ~1 Mpx front camera budget
warmstart: {d: 0.5, m: 32, shuffle: true}
train: {epochs: 30, lr: 1.0e-4, batch_size: 8, grad_accum: 1,   # 4 GPUs x 8 = the paper's global batch 32
        gradient_checkpointing: true,                      # ~98 GiB per GPU without it (check-model)
        save_steps: 500, save_total_limit: 2}              # resumable: re-run an interrupted stage to resume
refine: {k: 16, temperature: 1.0, max_new_tokens: 768,
         max_rows_per_pass: 64}                            # 16 demos x K 16 = 256 rows sampled in passes of 64
predict: {max_new_tokens: 1024, batch_size: 16, action_forcing: true}
baselines: [noreason, all, random, all_noreason, zeroshot]
