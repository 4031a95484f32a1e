"""Real Qwen3-VL architectures without weights: shipped ``config.json`` files, meta-device builds, LoRA inventories.

``rbencore_nav/data/model_configs/<name>.json`` holds the published ``config.json`` of each checkpoint the paper
recipes use (Qwen3-VL-4B-Instruct, Qwen3-VL-30B-A3B-Instruct), so sizes can be checked on any machine: the model is
built on the ``meta`` device (shapes, no storage), wrapped with the recipe's LoRA settings exactly as
:meth:`rbencore_nav.models.reasoner.Qwen3VLReasoner.create` does, and its parameters are counted.

MoE experts: the fused expert tensors of ``qwen3_vl_moe`` (``mlp.experts.gate_up_proj`` ``(E, 2 I, H)`` and
``mlp.experts.down_proj`` ``(E, H, I)``) are ``nn.Parameter`` s, not ``nn.Linear``, so the recipe's module regex gives
the MoE base attention-only LoRA. peft can adapt such tensors directly (``LoraConfig(target_parameters=...)``,
:data:`EXPERT_PARAMETERS`); :func:`lora_inventory` counts that option too, but the recipe does not use it (README,
"MoE experts").

Example:
    >>> src = resolve_architecture("checkpoints/Qwen3-VL-4B-Instruct")  # doctest: +SKIP
    >>> model = build_meta_model(load_arch_config(src.path))             # doctest: +SKIP
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav.models.loading import SUPPORTED_MODEL_TYPES

SHIPPED_DIR = Path(__file__).resolve().parents[1] / "data" / "model_configs"
EXPERT_PARAMETERS: tuple[str, ...] = ("mlp.experts.gate_up_proj", "mlp.experts.down_proj")
_LAYER_RE = re.compile(r"\.(layers|blocks)\.\d+\.")


def shipped_architectures() -> tuple[str, ...]:
    """Names of the shipped architecture configs (file stems under :data:`SHIPPED_DIR`)."""
    return tuple(sorted(p.stem for p in SHIPPED_DIR.glob("*.json")))


@dataclass(frozen=True)
class ArchSource:
    """Where an architecture config came from.

    Attributes:
        name: Checkpoint name (folder or file stem).
        path: The ``config.json`` used.
        origin: ``"checkpoint"`` (``base_path/config.json``), ``"shipped"`` or ``"given"`` (``--arch``).
    """

    name: str
    path: Path
    origin: str


def resolve_architecture(base_path: str, arch: str | None = None) -> ArchSource:
    """The config of ``base_path``: ``arch`` when given (a shipped name or a config.json / checkpoint folder), else
    ``base_path/config.json`` when the checkpoint is present, else the shipped config named like its folder."""
    if arch:
        p = Path(arch)
        if p.is_dir():
            p = p / "config.json"
        if p.is_file():
            return ArchSource(p.parent.name if p.name == "config.json" else p.stem, p, "given")
        if (SHIPPED_DIR / f"{arch}.json").is_file():
            return ArchSource(arch, SHIPPED_DIR / f"{arch}.json", "shipped")
        raise FileNotFoundError(f"--arch {arch!r}: neither a config.json / checkpoint folder nor a shipped "
                                f"architecture ({', '.join(shipped_architectures())})")
    if not base_path:
        raise ValueError("model.base_path is empty (the tiny model): nothing to size; pass --arch NAME "
                         f"({', '.join(shipped_architectures())})")
    ckpt = Path(base_path) / "config.json"
    if ckpt.is_file():
        return ArchSource(Path(base_path).name, ckpt, "checkpoint")
    shipped = SHIPPED_DIR / f"{Path(base_path).name}.json"
    if shipped.is_file():
        return ArchSource(Path(base_path).name, shipped, "shipped")
    raise FileNotFoundError(f"model.base_path {base_path}: no config.json there and no shipped architecture named "
                            f"{Path(base_path).name!r} ({', '.join(shipped_architectures())}); pass --arch")


def load_arch_config(path: str | Path) -> Any:
    """A ``Qwen3VLConfig`` / ``Qwen3VLMoeConfig`` from a ``config.json`` (model type checked, names the file)."""
    from transformers import CONFIG_MAPPING

    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{p}: not a readable config.json ({exc})") from None
    except RecursionError:
        raise ValueError(f"{p}: not a readable config.json (nested too deeply)") from None
    model_type = data.get("model_type") if isinstance(data, dict) else None
    if model_type not in SUPPORTED_MODEL_TYPES:
        raise ValueError(f"{p}: field 'model_type' is {model_type!r}; supported: {SUPPORTED_MODEL_TYPES}")
    return CONFIG_MAPPING[model_type].from_dict(data)


def build_meta_model(config: Any, dtype: str = "bfloat16") -> Any:
    """The model of ``config`` on the meta device (parameter shapes and dtype, no storage, no weights read)."""
    import torch
    from transformers import AutoModelForImageTextToText

    with torch.device("meta"):
        return AutoModelForImageTextToText.from_config(config, dtype=getattr(torch, dtype))


@dataclass(frozen=True)
class ParamGroup:
    """Parameter counts of one part of the model (after LoRA wrapping).

    Attributes:
        total: All parameters (base + adapter).
        trainable: Parameters with ``requires_grad`` (LoRA, modules_to_save).
    """

    total: int
    trainable: int

    @property
    def frozen(self) -> int:
        return self.total - self.trainable


@dataclass(frozen=True)
class LoraInventory:
    """What the LoRA settings reach in a model.

    Attributes:
        matched: ``((module pattern, count), ...)``: wrapped modules / parameters with layer indices folded to
            ``*`` (e.g. ``model.language_model.layers.*.self_attn.q_proj``, 36), in model order.
        groups: ``{"vision", "language", "lm_head"}`` -> :class:`ParamGroup` (tied heads count under language).
        target_regex: The module regex used.
        target_parameters: Parameter names adapted directly (peft ``target_parameters``; empty for the recipe).
        trainable_bytes_dtype: dtype of the trainable parameters (peft keeps adapters in float32).
        r, alpha: LoRA rank and alpha.
    """

    matched: tuple[tuple[str, int], ...]
    groups: Mapping[str, ParamGroup]
    target_regex: str
    target_parameters: tuple[str, ...] = ()
    trainable_bytes_dtype: str = "float32"
    r: int = 0
    alpha: int = 0

    @property
    def n_matched(self) -> int:
        return sum(n for _, n in self.matched)

    @property
    def total(self) -> ParamGroup:
        return ParamGroup(sum(g.total for g in self.groups.values()), sum(g.trainable for g in self.groups.values()))

    def to_dict(self) -> dict[str, Any]:
        return {"matched": [list(m) for m in self.matched], "n_matched": self.n_matched,
                "target_regex": self.target_regex, "target_parameters": list(self.target_parameters),
                "groups": {k: {"total": g.total, "trainable": g.trainable, "frozen": g.frozen}
                           for k, g in self.groups.items()},
                "total": {"total": self.total.total, "trainable": self.total.trainable, "frozen": self.total.frozen},
                "trainable_dtype": self.trainable_bytes_dtype, "r": self.r, "alpha": self.alpha}


def _group(name: str) -> str:
    if ".visual." in name or name.startswith("visual."):
        return "vision"
    return "lm_head" if "lm_head" in name else "language"


def _fold(names: Sequence[str]) -> tuple[tuple[str, int], ...]:
    counts: dict[str, int] = {}
    for n in names:
        key = _LAYER_RE.sub(lambda m: f".{m.group(1)}.*.", n)
        counts[key] = counts.get(key, 0) + 1
    return tuple(counts.items())


def _label(name: str, module: Any) -> str:
    """A wrapped module's name in the base model (a ParamWrapper adds the adapted parameter's name)."""
    name = name.removeprefix("base_model.model.").replace(".base_layer", "")
    param = getattr(module, "parameter_name", None)
    return f"{name}.{param}" if param else name


def lora_inventory(model: Any, *, r: int, alpha: int, target_regex: str, modules_to_save: Sequence[str] = (),
                   target_parameters: Sequence[str] = ()) -> tuple[Any, LoraInventory]:
    """Wrap ``model`` (meta or real) with the recipe's LoRA settings and count what trains.

    Args:
        model: A Qwen3-VL model (consumed: it becomes the base of the returned peft model).
        r, alpha, target_regex, modules_to_save: As in ``Qwen3VLReasoner.create``.
        target_parameters: Parameter names for peft ``target_parameters`` (e.g. :data:`EXPERT_PARAMETERS`).

    Returns:
        ``(peft model, inventory)``.
    """
    import torch
    from peft import LoraConfig, get_peft_model
    from peft.tuners.lora import LoraLayer

    cfg = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=0.0, target_modules=target_regex, bias="none",
                     task_type="CAUSAL_LM", modules_to_save=list(modules_to_save) or None,
                     target_parameters=list(target_parameters) or None)
    device = next(model.parameters()).device
    with torch.device(device):
        pm = get_peft_model(model, cfg)
    wrapped = [_label(n, m) for n, m in pm.named_modules() if isinstance(m, LoraLayer)]
    groups: dict[str, list[int]] = {"vision": [0, 0], "language": [0, 0], "lm_head": [0, 0]}
    dtypes = set()
    for n, p in pm.named_parameters():
        g = groups[_group(n)]
        g[0] += p.numel()
        if p.requires_grad:
            g[1] += p.numel()
            dtypes.add(str(p.dtype).replace("torch.", ""))
    inv = LoraInventory(_fold(wrapped), {k: ParamGroup(*v) for k, v in groups.items()}, target_regex,
                        tuple(target_parameters), "/".join(sorted(dtypes)) or "none", r, alpha)
    return pm, inv
