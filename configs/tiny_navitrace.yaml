# The bundled NaviTrace sample (8 synthetic validation scenarios, precomputed VQA primitives) with the tiny model.
# Split by sample: the last 25 % of the sorted sample ids (2 scenarios, 8 demonstrations) are held out for
# evaluation, the other 6 scenarios (22 demonstrations) train. Paper navigation setting d 0.5, M 8, K 4, T 0.7.
# Usage: rbencore-nav train --stage warmstart --config configs/tiny_navitrace.yaml --run-dir runs/nt_warm
name: tiny_navitrace_sample
seed: 0
data: {domain: navigation, source: navitrace-sample}
model: {tiny_hidden: 64, tiny_layers: 2, tiny_vocab: 1024, lora_r: 32, lora_alpha: 64, train_embeddings: true, min_pixels: 1024, max_pixels: 4096}
warmstart: {d: 0.5, m: 8, shuffle: true}
train: {epochs: 100, max_steps: 150, lr: 3.0e-3, batch_size: 8, time_budget_s: 120}
refine: {k: 4, temperature: 0.7, max_new_tokens: 400}
predict: {max_new_tokens: 512, batch_size: 8}
