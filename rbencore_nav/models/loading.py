"""Load a local Qwen3-VL checkpoint folder (real 2B/4B/8B/30B-A3B or our tiny one) without torchvision.

Never uses ``AutoProcessor`` (it builds a video processor, which needs torchvision): the tokenizer comes from
``AutoTokenizer``, the image processor from ``Qwen2VLImageProcessorPil.from_pretrained`` with an explicit pixel
budget, and both are wrapped in :class:`ImageOnlyQwen3VLProcessor` with the checkpoint's own chat template.

Example:
    >>> model, processor = load_base("checkpoints/Qwen3-VL-2B-Instruct", max_pixels=256 * 32 * 32)  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch
from transformers import Qwen2VLImageProcessorPil, Qwen3VLProcessor

from rbencore_nav.core.strict_json import load_json
from rbencore_nav.models.weights import WeightsError, check_loading_info, checkpoint_weight_files, safetensors_shapes

logger = logging.getLogger(__name__)

#: One Qwen3-VL visual token covers 32×32 px (16 px patches, 2×2 merge).
PIXELS_PER_TOKEN = 32 * 32
DEFAULT_MIN_PIXELS = PIXELS_PER_TOKEN
DEFAULT_MAX_PIXELS = 256 * PIXELS_PER_TOKEN
SUPPORTED_MODEL_TYPES = ("qwen3_vl", "qwen3_vl_moe")
ARCHITECTURES = {"qwen3_vl": "Qwen3VLForConditionalGeneration", "qwen3_vl_moe": "Qwen3VLMoeForConditionalGeneration"}
"""The model class each supported ``model_type`` loads; ``config.json``'s ``architectures`` must agree."""


class ImageOnlyQwen3VLProcessor(Qwen3VLProcessor):
    """``Qwen3VLProcessor`` that accepts ``video_processor=None`` (no torchvision needed; images only).

    Do not call ``save_pretrained`` on it: save the tokenizer and the image processor separately.
    """

    def check_argument_for_proper_class(self, argument_name: str, argument: Any) -> Any:
        if argument is None:
            return None
        return super().check_argument_for_proper_class(argument_name, argument)


def resolve_device(device: str | torch.device | None = None) -> torch.device:
    """CUDA (``cuda:$LOCAL_RANK`` under torchrun) when available, else CPU; an explicit device wins."""
    if device is not None:
        return torch.device(device)
    if torch.cuda.is_available():
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    return torch.device("cpu")


def resolve_dtype(dtype: str | torch.dtype | None, device: torch.device) -> torch.dtype:
    """bf16 on CUDA, float32 on CPU, unless given (``"bfloat16"``, ``"float32"``, ... or a torch dtype)."""
    if dtype is None:
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    value = getattr(torch, str(dtype).replace("torch.", ""), None)
    if not isinstance(value, torch.dtype):
        raise ValueError(f"unknown dtype {dtype!r}; use e.g. 'bfloat16' or 'float32'")
    return value


def read_model_type(path: Path) -> str:
    """The ``model_type`` of ``path/config.json``; raises naming the file when it is missing or unsupported."""
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file}: no config.json; is {path} a Hugging Face checkpoint folder?")
    cfg = load_json(cfg_file)
    if not isinstance(cfg, dict):
        raise ValueError(f"{cfg_file}: expected a JSON object, got {type(cfg).__name__}")
    model_type = cfg.get("model_type")
    if model_type not in SUPPORTED_MODEL_TYPES:
        raise ValueError(f"{cfg_file}: model_type {model_type!r} is not supported; valid: {SUPPORTED_MODEL_TYPES}")
    archs = cfg.get("architectures")
    if archs is not None and ARCHITECTURES[model_type] not in (archs if isinstance(archs, list) else [archs]):
        raise WeightsError(f"{cfg_file}: model_type {model_type!r} needs architectures "
                           f"[{ARCHITECTURES[model_type]!r}], the file says {archs!r} (architecture mismatch)")
    return model_type


def read_chat_template(path: Path, tokenizer: Any) -> str:
    """The checkpoint's chat template: ``chat_template.jinja``, else ``chat_template.json``, else the tokenizer's."""
    jinja = path / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text(encoding="utf-8")
    js = path / "chat_template.json"
    if js.is_file():
        data = load_json(js)
        if not isinstance(data, dict) or not isinstance(data.get("chat_template"), str):
            raise ValueError(f"{js}: expected an object with a string field 'chat_template'")
        return data["chat_template"]
    template = getattr(tokenizer, "chat_template", None)
    if not template:
        raise ValueError(f"{path}: no chat template (chat_template.jinja / chat_template.json / tokenizer_config)")
    return template


def load_image_processor(path: str | Path, min_pixels: int = DEFAULT_MIN_PIXELS,
                         max_pixels: int = DEFAULT_MAX_PIXELS) -> Qwen2VLImageProcessorPil:
    """The checkpoint's image processor with the pixel budget forced to ``[min_pixels, max_pixels]``.

    ``max_pixels`` alone can be ignored by ``from_pretrained`` (huggingface/transformers#41955), so the ``size``
    dict and the legacy keys are all set, and the result is checked.
    """
    if not 0 < min_pixels <= max_pixels:
        raise ValueError(f"pixel budget must satisfy 0 < min_pixels <= max_pixels, got {min_pixels}, {max_pixels}")
    size = {"shortest_edge": int(min_pixels), "longest_edge": int(max_pixels)}
    ip = Qwen2VLImageProcessorPil.from_pretrained(str(path), local_files_only=True, size=dict(size),
                                                  min_pixels=int(min_pixels), max_pixels=int(max_pixels))
    got = {"shortest_edge": ip.size["shortest_edge"], "longest_edge": ip.size["longest_edge"]}
    if got != size:
        raise RuntimeError(f"{path}: image processor ignored the pixel budget: wanted {size}, got {got}")
    return ip


def build_processor(path: str | Path, tokenizer: Any, image_processor: Any) -> ImageOnlyQwen3VLProcessor:
    """Wrap tokenizer + image processor with the checkpoint's chat template (read from ``path``)."""
    template = read_chat_template(Path(path), tokenizer)
    tokenizer.chat_template = template
    return ImageOnlyQwen3VLProcessor(image_processor=image_processor, tokenizer=tokenizer, video_processor=None,
                                     chat_template=template)


def load_base(path: str | Path, *, device: str | torch.device | None = None, dtype: str | torch.dtype | None = None,
              min_pixels: int = DEFAULT_MIN_PIXELS, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[Any, Any]:
    """Load a local Qwen3-VL (dense or MoE) checkpoint and its image-only processor, offline.

    Args:
        path: Checkpoint folder (config.json, safetensors, tokenizer files, preprocessor_config.json, template).
        device: Target device; default CUDA (bf16) when available, else CPU (float32).
        dtype: Weight dtype; default by device (see :func:`resolve_dtype`).
        min_pixels: Smallest image area after resizing (images are upscaled to it), in pixels.
        max_pixels: Largest image area after resizing; one visual token per 32×32 px.

    The weights must match the model exactly (:mod:`rbencore_nav.models.weights`): a missing, unexpected or
    mis-shaped tensor, a truncated file, a pickle-only checkpoint or an ``architectures`` entry of another model
    type is a :class:`~rbencore_nav.models.weights.WeightsError` naming the file, never a half-random model.

    Returns:
        ``(model, processor)``: the model in eval mode on ``device`` (``model.device``/``model.dtype`` record
        where it went) and an :class:`ImageOnlyQwen3VLProcessor`.
    """
    from transformers import AutoModelForImageTextToText, AutoTokenizer, Qwen3VLForConditionalGeneration

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"checkpoint folder {path} does not exist")
    model_type = read_model_type(path)
    dev = resolve_device(device)
    dt = resolve_dtype(dtype, dev)
    tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    processor = build_processor(path, tokenizer, load_image_processor(path, min_pixels, max_pixels))
    files = checkpoint_weight_files(path)
    for file in files:
        safetensors_shapes(file)  # a truncated or foreign file is refused here, named
    cls = Qwen3VLForConditionalGeneration if model_type == "qwen3_vl" else AutoModelForImageTextToText
    kwargs: dict[str, Any] = {"dtype": dt, "local_files_only": True, "use_safetensors": True,
                              "output_loading_info": True, "ignore_mismatched_sizes": True}
    if dev.type == "cuda":
        kwargs["device_map"] = {"": str(dev)}
    model, info = cls.from_pretrained(str(path), **kwargs)
    check_loading_info(files[0] if len(files) == 1 else path, info, type(model).__name__)
    if dev.type != "cuda":
        model = model.to(dev)
    model.eval()
    logger.debug("loaded %s (%s) from %s on %s as %s", type(model).__name__, model_type, path, dev, dt)
    return model, processor
