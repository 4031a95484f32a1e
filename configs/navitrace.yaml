# Paper setting Q5: NaviTrace multi-embodiment navigation (App. D; Table "Experimental Configuration Details").
# Qwen3-VL-30B-A3B-Instruct MoE, self-generated VQA primitives, the SEVEN embodiment primitives (Weather, the Q6
# distractor, is left out: configs/navitrace_weather.yaml), d = 0.5, M = 8, K = 4, posterior temperature 0.7,
# batch 16 for 8 epochs, evaluation on a 20 % holdout of the scenes. lr / LoRA / pixel budget are our choices.
# Data: rbencore-nav convert navitrace --parquet data/navitrace --out runs/navitrace --holdout 0.2 --holdout-seed 0 ...
# (one conversion serves Q5 and Q6: it asks the VQA for all eight primitives; data.primitives picks the trained ones)
name: navitrace
seed: 0
data:
  domain: navigation
  source: jsonl
  train: runs/navitrace/demos.jsonl           # every demonstration of the conversion
  split: runs/navitrace/split.json            # scene holdout: its train side trains, its test side is evaluated
  eval_gt: data/navitrace                     # Hugging Face parquet folder (data/validation-*.parquet)
  primitives: [Terrain, Obstacles, Affordances, Plan, Move, Social, Counterfactuals]
model:
  base_path: checkpoints/Qwen3-VL-30B-A3B-Instruct
  lora_r: 16                                  # our choice; LoRA on attention only (the fused experts: README)
  lora_alpha: 32                              # our choice
  min_pixels: 200704                          # our choice: 448x448 minimum
  max_pixels: 1605632                         # our choice: ~1.6 Mpx (1568 visual tokens)
warmstart: {d: 0.5, m: 8, shuffle: false}
train: {epochs: 8, lr: 1.0e-4, batch_size: 2, grad_accum: 2,   # 4 GPUs x 2 x 2 = the paper's batch 16 (1 GPU: grad_accum 8)
        gradient_checkpointing: true,                      # ~151 GiB per GPU without it (check-model)
        save_steps: 200, save_total_limit: 2}              # resumable: re-run an interrupted stage to resume
refine: {k: 4, temperature: 0.7, max_new_tokens: 1536,
         max_rows_per_pass: 16}                            # 16 demos x K 4 = 64 rows sampled in passes of 16
predict: {max_new_tokens: 2048, batch_size: 8, action_forcing: false}
baselines: [noreason, all, random, all_noreason, zeroshot]

# NaviTrace score presets the studies report (the first is the headline)
eval:
  metrics: [navitrace, navitrace-strict]
