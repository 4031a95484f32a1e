"""check-model on the shipped real architectures (meta device) and LoRA on MoE experts (a tiny real MoE model).

Expected counts are computed here from the config JSON by hand formulas (independent of transformers' modules); the
30B-A3B total also equals the published checkpoint's parameter count (its safetensors index: 31,070,754,032).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from rbencore_nav.models.arch import EXPERT_PARAMETERS, SHIPPED_DIR, lora_inventory, shipped_architectures
from rbencore_nav.models.memory import ArchSummary
from rbencore_nav.recipe.check import RunShape, check_model
from rbencore_nav.recipe.config import load_config

REPO = Path(__file__).resolve().parents[2]
R = 16  # lora_r of both paper configs


def _cfg(name: str) -> dict:
    return json.loads((SHIPPED_DIR / f"{name}.json").read_text())


def expected_params(c: dict) -> dict[str, int]:
    """Parameter counts of a Qwen3-VL (MoE) config by hand: text decoder, vision tower (+ mergers), untied head."""
    t, v = c["text_config"], c["vision_config"]
    h, hd, q, kv = t["hidden_size"], t["head_dim"], t["num_attention_heads"], t["num_key_value_heads"]
    attn = h * q * hd + 2 * h * kv * hd + q * hd * h + 2 * hd  # q, k, v, o projections + q/k norms
    if "num_experts" in t:
        e, i = t["num_experts"], t["moe_intermediate_size"]
        mlp = e * (h * 2 * i + i * h) + e * h  # fused gate_up + down per expert, router
    else:
        mlp = 3 * h * t["intermediate_size"]
    embed = t["vocab_size"] * h
    text = embed + t["num_hidden_layers"] * (attn + mlp + 2 * h) + h
    hv, iv, out, m = v["hidden_size"], v["intermediate_size"], v["out_hidden_size"], v["hidden_size"] * 4
    block = 4 * hv + (hv * 3 * hv + 3 * hv) + (hv * hv + hv) + (hv * iv + iv) + (iv * hv + hv)
    patch = hv * v["in_channels"] * v["temporal_patch_size"] * v["patch_size"] ** 2 + hv
    merger = (m * m + m) + (m * out + out)
    vision = (patch + v["num_position_embeddings"] * hv + v["depth"] * block + 2 * hv + merger
              + len(v["deepstack_visual_indexes"]) * (2 * m + merger))
    head = 0 if c["tie_word_embeddings"] else embed
    return {"language": text, "vision": vision, "lm_head": head}


def lora_params(c: dict, experts: bool = False) -> int:
    """Trainable LoRA parameters: r x (in + out) per adapted matrix (x E for a fused expert tensor)."""
    t = c["text_config"]
    h, q, kv = t["hidden_size"], t["num_attention_heads"] * t["head_dim"], t["num_key_value_heads"] * t["head_dim"]
    per_layer = R * ((h + q) + 2 * (h + kv) + (q + h))
    if "num_experts" in t:
        if experts:
            i = t["moe_intermediate_size"]
            per_layer += t["num_experts"] * R * ((h + 2 * i) + (i + h))
    else:
        per_layer += 3 * R * (h + t["intermediate_size"])
    return t["num_hidden_layers"] * per_layer


@pytest.fixture(scope="module")
def checks() -> dict:
    torch.set_num_threads(2)
    return {"4b": check_model(load_config(REPO / "configs" / "nuscenes_av.yaml")),
            "30b": check_model(load_config(REPO / "configs" / "navitrace.yaml"), shape=RunShape(strategy="fsdp"))}


def test_shipped_architectures_are_the_paper_models() -> None:
    assert shipped_architectures() == ("Qwen3-VL-30B-A3B-Instruct", "Qwen3-VL-4B-Instruct")


@pytest.mark.parametrize("key,name", [("4b", "Qwen3-VL-4B-Instruct"), ("30b", "Qwen3-VL-30B-A3B-Instruct")])
def test_counts_match_hand_formulas(checks, key: str, name: str) -> None:
    res, c = checks[key], _cfg(name)
    assert res.source.name == name and res.source.origin == "shipped" and not res.problems
    want, inv = expected_params(c), res.inventory
    assert inv.groups["vision"].total == want["vision"] and inv.groups["vision"].trainable == 0
    assert inv.groups["lm_head"].total == want["lm_head"] and inv.groups["lm_head"].trainable == 0
    assert inv.groups["language"].frozen == want["language"]
    assert inv.total.trainable == inv.groups["language"].trainable == lora_params(c)
    assert inv.trainable_bytes_dtype == "float32"


def test_published_sizes_and_matched_modules(checks) -> None:
    four, moe = checks["4b"].inventory, checks["30b"].inventory
    assert four.total.frozen == 4_437_815_808 and four.total.trainable == 33_030_144
    assert moe.total.frozen == 31_070_754_032 and moe.total.trainable == 13_369_344
    lm = "model.language_model.layers.*."
    assert dict(four.matched) == {lm + n: 36 for n in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                                                       "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj",
                                                       "mlp.down_proj")}
    assert dict(moe.matched) == {lm + f"self_attn.{p}_proj": 48 for p in "qkvo"}  # no expert, no router
    opt = checks["30b"].experts_option
    assert opt.total.trainable - moe.total.trainable == lora_params(_cfg("Qwen3-VL-30B-A3B-Instruct"), True) - \
        lora_params(_cfg("Qwen3-VL-30B-A3B-Instruct")) == 629_145_600
    assert dict(opt.matched)[lm + "mlp.experts.gate_up_proj"] == 48


def test_memory_terms(checks) -> None:
    c = _cfg("Qwen3-VL-4B-Instruct")["text_config"]
    arch = ArchSummary.from_config(type("C", (), {"text_config": type("T", (), c)})())
    # per token and layer: 2H + 3q + 3kv (attention) + 2H + 4I (SwiGLU), in elements
    assert arch.activation_elems() == 2 * 2560 + 3 * 4096 + 3 * 1024 + 2 * 2560 + 4 * 9728 == 64_512
    assert arch.kv_bytes_per_token(2) == 2 * 36 * 8 * 128 * 2
    train_ckpt, refine, score, predict = checks["4b"].estimates  # nuscenes_av: checkpointing on
    assert [e.title for e in checks["4b"].estimates] == ["train with activation checkpointing", "refine sample",
                                                          "refine score", "predict generate"]
    lines = {x.name: x.bytes for x in train_ckpt.lines}
    assert lines["base weights (frozen)"] == 4_437_815_808 * 2
    assert lines["activations (checkpointed)"] == 8 * 2260 * (36 * 2560 * 2 + 64_512 * 2)  # batch 8, 2,260 tokens
    assert lines["logits at trained positions"] == 8 * 768 * 151_936 * 10
    plain = check_model(load_config(REPO / "configs" / "nuscenes_av.yaml",
                                    ["train.gradient_checkpointing=false"])).estimates[0]
    assert plain.title == "train"
    assert dict((x.name, x.bytes) for x in plain.lines)["activations"] == 8 * (980 + 512 + 768) * 36 * 64_512 * 2
    assert train_ckpt.total_bytes < plain.total_bytes
    refine_lines = dict((x.name, x.bytes) for x in refine.lines)
    assert refine_lines["KV cache"] == 64 * 2260 * 147_456  # refine.max_rows_per_pass 64 of 16 demos x K 16
    # prefill working set per token: (3 H + q + 2 kv + 2 I) x 2 B
    assert refine_lines["prefill working set (one layer)"] == 64 * 1492 * (3 * 2560 + 4096 + 2048 + 2 * 9728) * 2
    assert dict((x.name, x.bytes) for x in score.lines)["scoring logits"] == 16 * 768 * 151_936 * 6
    fsdp = {x.name: x.bytes for x in checks["30b"].estimates[0].lines}
    assert fsdp["base weights (frozen)"] == 31_070_754_032 * 2 / 4


@pytest.mark.parametrize("name", ["nuscenes_av", "navitrace", "navitrace_weather"])
def test_shipped_paper_configs_fit_80_gib_in_every_phase(cli_run, name: str) -> None:
    cfg = load_config(REPO / "configs" / f"{name}.yaml")
    res = check_model(cfg)
    assert not res.problems and all(res.fits(e) for e in res.estimates) and len(res.estimates) == 4
    assert all(e.total_bytes <= 80 * 2 ** 30 for e in res.estimates)
    assert cfg.train.gradient_checkpointing
    assert cfg.train.batch_size * cfg.train.grad_accum * 4 == {"nuscenes_av": 32}.get(name, 16)  # paper batches
    rc, out = cli_run("check-model", "--config", REPO / "configs" / f"{name}.yaml")
    assert rc == 0 and "DOES NOT FIT" not in out and "every phase fits 80 GiB" in out


def test_a_phase_that_does_not_fit_fails_naming_phase_and_knob(cli_run) -> None:
    cfg = REPO / "configs" / "nuscenes_av.yaml"
    rc, out = cli_run("check-model", "--config", cfg, "--set", "train.gradient_checkpointing=false")
    assert rc == 1
    assert "CHECK FAILED: phase 'train' needs 97.8 GiB per GPU, more than 80 GiB: set " \
           "train.gradient_checkpointing=true (24.9 GiB)" in out
    rc, out = cli_run("check-model", "--config", cfg, "--set", "refine.max_rows_per_pass=256")
    assert rc == 1 and "phase 'refine sample'" in out and "set refine.max_rows_per_pass to at most" in out
    rc, out = cli_run("check-model", "--config", cfg, "--gpu-memory", "20")
    assert rc == 1 and "phase 'train with activation checkpointing' needs 24.9 GiB" in out
    assert "lower train.batch_size and raise train.grad_accum" in out


def test_automatic_rows_per_pass_fill_the_gpu(cli_run) -> None:
    from rbencore_nav.models.memory import generation_row_bytes

    cfg = load_config(REPO / "configs" / "nuscenes_av.yaml", ["refine.max_rows_per_pass=0"])
    res = check_model(cfg)
    refine = res.estimates[1]
    rows = int(refine.shape.split(" rows per pass")[0])
    assert 64 < rows < 256 and res.fits(refine)
    arch = ArchSummary.from_config(type("C", (), {"text_config": type("T", (), _cfg("Qwen3-VL-4B-Instruct")[
        "text_config"])})())
    row = generation_row_bytes(arch, prompt_len=1492, new_tokens=768, dtype_bytes=2)
    assert refine.total_bytes + row > (80 - 1) * 2 ** 30  # one more row would break the 1 GiB reserve


def test_recipe_preflight_refuses_a_config_that_does_not_fit_the_free_memory(cli_run, monkeypatch, tmp_path) -> None:
    """train / refine on CUDA size their phases against the device's free memory before loading anything
    (a fake free-memory value here; no GPU needed)."""
    import rbencore_nav.cli.recipe_args as recipe_args
    from rbencore_nav.recipe.check import memory_preflight

    cfg = load_config(REPO / "configs" / "nuscenes_av.yaml")
    assert memory_preflight(cfg, "train", gpu_memory_gib=80.0) == []
    [msg] = memory_preflight(cfg, "train", gpu_memory_gib=20.0)
    assert msg.startswith("phase 'train with activation checkpointing' needs 24.7 GiB per GPU, more than 20 GiB")
    assert memory_preflight(cfg, "refine", gpu_memory_gib=20.0) != []
    assert memory_preflight(load_config(None), "train", gpu_memory_gib=0.001) == []  # the tiny model: nothing

    monkeypatch.setattr(recipe_args, "cuda_free_gib", lambda: 20.0)
    argv = ["train", "--stage", "warmstart", "--config", REPO / "configs" / "nuscenes_av.yaml",
            "--run-dir", tmp_path / "warm", "--data-root", tmp_path / "cache"]
    rc, out = cli_run(*argv)
    assert rc == 2 and "does not fit this GPU (20.0 GiB free)" in out and "phase 'train with activation" in out
    assert "--no-memory-check" in out and not (tmp_path / "warm").exists()
    rc, out = cli_run(*argv, "--no-memory-check")
    assert rc == 2 and "does not fit" not in out  # past the check: now the missing data is the error
    ablate = ["ablate", "--config", REPO / "configs" / "nuscenes_av.yaml", "--param", "refine.k", "--values", "8,32",
              "--out", tmp_path / "study"]
    rc, out = cli_run(*ablate)
    assert rc == 2 and "train/refine: the config does not fit this GPU (20.0 GiB free)" in out
    assert not (tmp_path / "study").exists()
    monkeypatch.setattr(recipe_args, "cuda_free_gib", lambda: 80.0)
    rc, out = cli_run(*argv)
    assert rc == 2 and "does not fit" not in out


def test_cli_prints_counts_units_and_assumptions(cli_run) -> None:
    rc, out = cli_run("check-model", "--config", REPO / "configs" / "nuscenes_av.yaml", "--set", "train.batch_size=1")
    assert rc == 0
    assert "4,437,815,808" in out and "33,030,144" in out and "vision" in out
    assert "memory per GPU, train with activation checkpointing [ddp x 4 GPU(s), bfloat16, batch 1/GPU" in out
    assert " GiB" in out
    assert "assumptions:" in out and "check passed" in out
    rc, out = cli_run("check-model", "--config", REPO / "configs" / "nuscenes_av.yaml", "--lora-experts")
    assert rc == 2 and "needs a MoE architecture" in out


def test_vision_reaching_regex_fails_the_check(cli_run, monkeypatch) -> None:
    import rbencore_nav.models.artifacts as records

    monkeypatch.setattr(records, "TARGET_REGEX", r".*(visual\.blocks\.\d+\.attn\.qkv|self_attn\.q_proj)")
    rc, out = cli_run("check-model", "--config", REPO / "configs" / "nuscenes_av.yaml", "--json")
    assert rc == 1
    res = json.loads(out[out.index("{"):])
    assert res["lora"]["groups"]["vision"]["trainable"] == 24 * R * (1024 + 3 * 1024)  # 24 blocks' qkv
    assert "vision-tower parameters are trainable" in res["problems"][0]


@pytest.fixture
def cli_run(capsys):
    from rbencore_nav.cli.main import main

    def run(*argv: object) -> tuple[int, str]:
        capsys.readouterr()
        rc = main([str(a) for a in argv])
        cap = capsys.readouterr()
        return rc, cap.out + cap.err

    return run


# ---------------------------------------------------------------- LoRA on MoE experts, tiny real model


def _tiny_moe():
    from transformers import Qwen3VLMoeConfig, Qwen3VLMoeForConditionalGeneration

    text = dict(vocab_size=96, hidden_size=32, intermediate_size=64, moe_intermediate_size=16, num_experts=4,
                num_experts_per_tok=2, num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=1,
                head_dim=16, decoder_sparse_step=1, mlp_only_layers=[], pad_token_id=0,
                rope_parameters={"rope_type": "default", "rope_theta": 5e5, "mrope_section": [4, 2, 2],
                                 "mrope_interleaved": True})
    vision = dict(depth=1, hidden_size=16, intermediate_size=32, num_heads=2, patch_size=16, temporal_patch_size=2,
                  spatial_merge_size=2, out_hidden_size=32, num_position_embeddings=16, deepstack_visual_indexes=[0])
    cfg = Qwen3VLMoeConfig(text_config=text, vision_config=vision, image_token_id=90, video_token_id=91,
                           vision_start_token_id=92, vision_end_token_id=93, tie_word_embeddings=False)
    torch.manual_seed(0)
    return Qwen3VLMoeForConditionalGeneration(cfg).eval()


def test_moe_expert_lora_trains_saves_and_reloads(tmp_path: Path) -> None:
    from peft import PeftModel

    from rbencore_nav.models.artifacts import TARGET_REGEX

    ids = torch.tensor([[1, 5, 9, 13, 17, 21, 25, 29]])
    _, plain = lora_inventory(_tiny_moe(), r=4, alpha=8, target_regex=TARGET_REGEX)
    assert dict(plain.matched) == {f"model.language_model.layers.*.self_attn.{p}_proj": 2 for p in "qkvo"}
    base = _tiny_moe()
    with torch.no_grad():
        ref = base(input_ids=ids).logits
    pm, inv = lora_inventory(base, r=4, alpha=8, target_regex=TARGET_REGEX, target_parameters=EXPERT_PARAMETERS)
    attn = 2 * 4 * ((32 + 32) + 2 * (32 + 16) + (32 + 32))
    experts = 2 * 4 * 4 * ((32 + 2 * 16) + (16 + 32))  # layers x E x r x ((H + 2I) + (I + H))
    assert inv.total.trainable == attn + experts and inv.groups["vision"].trainable == 0
    with torch.no_grad():
        assert torch.equal(pm(input_ids=ids).logits, ref)  # LoRA B starts at zero
    opt = torch.optim.SGD([p for p in pm.parameters() if p.requires_grad], lr=0.5)
    for _ in range(2):
        loss = pm(input_ids=ids, labels=ids).loss
        loss.backward()
        opt.step()
        opt.zero_grad()
    moved = [n for n, p in pm.named_parameters() if "experts" in n and "lora_B" in n and p.abs().sum() > 0]
    assert len(moved) == 4  # gate_up and down of both layers
    with torch.no_grad():
        trained = pm(input_ids=ids).logits
    assert not torch.equal(trained, ref)
    pm.save_pretrained(tmp_path / "adapter")
    again = PeftModel.from_pretrained(_tiny_moe(), tmp_path / "adapter").eval()
    with torch.no_grad():
        assert torch.equal(again(input_ids=ids).logits, trained)
