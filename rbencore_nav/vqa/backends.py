"""VQA backends (the model behind :func:`rbencore_nav.vqa.runs.run_vqa`).

Backends sit behind :class:`VQABackend` and are registered by name in :data:`VQA_BACKENDS`:

* ``transformers``: a local VLM folder (``AutoModelForImageTextToText`` + ``AutoProcessor``, never downloads);
* ``openai``: an OpenAI-compatible ``/chat/completions`` endpoint (:mod:`rbencore_nav.vqa.endpoint`);
* ``precomputed``: responses from a JSONL file ``{"sample_id", "embodiment", "text"}``.
"""

from __future__ import annotations

import base64
import concurrent.futures
import hashlib
import io
import json
import logging
import os
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rbencore_nav.core.redact import redact, register_secret
from rbencore_nav.core.registry import Registry
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.vqa.endpoint import JSONEndpoint, RetryPolicy, body_excerpt

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class VQARequest:
    """One VQA query.

    Attributes:
        key: ``(sample_id, embodiment)``.
        prompt: The user-turn text (:func:`build_vqa_prompt`).
        image: The ``PIL.Image`` shown with it (the scene with the path overlaid).
    """

    key: tuple[str, str]
    prompt: str
    image: Any


class VQABatchError(RuntimeError):
    """Some requests of a batch failed; ``results`` holds the answers that did come back.

    Attributes:
        results: ``{request index: text}`` for the successful requests.
        errors: ``{request index: error message}`` for the failed ones.
    """

    def __init__(self, results: Mapping[int, str], errors: Mapping[int, str]) -> None:
        self.results = dict(results)
        self.errors = dict(errors)
        super().__init__(f"{len(self.errors)} of {len(self.results) + len(self.errors)} VQA requests failed: "
                         + "; ".join(f"#{i}: {e}" for i, e in sorted(self.errors.items())[:3]))


class VQABackend(ABC):
    """Answers VQA requests; one instance per run."""

    name: str = "abstract"

    @property
    def fingerprint(self) -> str:
        """Identifies what this backend would answer (model, settings); part of the cache key."""
        return self.name

    @abstractmethod
    def generate(self, requests: list[VQARequest]) -> list[str]:
        """One response text per request, in order. Partial failure raises :class:`VQABatchError`."""


VQA_BACKENDS: Registry[Callable[..., VQABackend]] = Registry("VQA backend")


def register_vqa_backend(name: str) -> Callable[[type[VQABackend]], type[VQABackend]]:
    """Class decorator registering a backend factory under ``name``."""
    def deco(cls: type[VQABackend]) -> type[VQABackend]:
        VQA_BACKENDS.register(name, cls)
        return cls
    return deco


def make_vqa_backend(name: str, **options: Any) -> VQABackend:
    """Instantiate the backend registered as ``name`` with ``options`` (unknown name lists the valid ones)."""
    return VQA_BACKENDS.get(name)(**options)


@register_vqa_backend("precomputed")
class PrecomputedBackend(VQABackend):
    """Responses read from a JSONL file of ``{"sample_id", "embodiment", "text"}`` records.

    Args:
        responses: The JSONL path. Duplicate keys or records without ``text`` raise naming the line.
    """

    name = "precomputed"

    def __init__(self, responses: str | Path) -> None:
        self.path = Path(responses)
        if not self.path.is_file():
            raise FileNotFoundError(f"precomputed VQA responses file {self.path} does not exist")
        self._texts: dict[tuple[str, str], str] = {}
        for lineno, rec in iter_jsonl(self.path):
            if not isinstance(rec, dict) or not all(isinstance(rec.get(k), str)
                                                    for k in ("sample_id", "embodiment", "text")):
                raise ValueError(f"{self.path}:{lineno}: the record needs string fields sample_id, embodiment, text")
            key = (rec["sample_id"], rec["embodiment"])
            if key in self._texts:
                raise ValueError(f"{self.path}:{lineno}: the record repeats key {key}")
            self._texts[key] = rec["text"]
        self._digest = hashlib.sha256(self.path.read_bytes()).hexdigest()[:16]

    @property
    def fingerprint(self) -> str:
        """``precomputed:<digest of the responses file>``."""
        return f"precomputed:{self._digest}"

    def generate(self, requests: list[VQARequest]) -> list[str]:
        """The stored response of each request; absent keys raise :class:`VQABatchError`."""
        results, errors = {}, {}
        for i, r in enumerate(requests):
            if r.key in self._texts:
                results[i] = self._texts[r.key]
            else:
                errors[i] = f"KeyError: no response for {r.key} in {self.path}"
        if errors:
            raise VQABatchError(results, errors)
        return [results[i] for i in range(len(requests))]


def image_data_url(image: Any, fmt: str = "PNG") -> str:
    """``data:image/...;base64,...`` URL of a PIL image."""
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format=fmt)
    return f"data:image/{fmt.lower()};base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


@register_vqa_backend("openai")
class OpenAIBackend(VQABackend):
    """An OpenAI-compatible ``POST {base_url}/chat/completions`` endpoint (vLLM, SGLang, OpenAI, ...).

    Requests go through :class:`rbencore_nav.vqa.endpoint.JSONEndpoint` (``httpx2``): redirects are refused,
    never followed, error replies are reduced to status, reason and a redacted excerpt, and the API key is
    registered with :func:`rbencore_nav.core.redact.register_secret` so no message or file carries it.

    Args:
        base_url: e.g. ``http://127.0.0.1:8000/v1`` (no user info: the key comes from ``api_key_env``).
        model: Model name sent in the request.
        api_key_env: Environment variable holding the API key (``Authorization: Bearer``); None sends none.
        temperature: Sampling temperature.
        max_tokens: Response cap.
        timeout_s: Per-request timeout.
        retries: Extra attempts after a timeout, connection error or HTTP 408/409/425/429/5xx.
        backoff_s: First retry delay; doubles each attempt.
        concurrency: Requests in flight at once (thread pool).
        seed: Sent as ``seed`` (servers that support it become reproducible).
    """

    name = "openai"

    def __init__(self, base_url: str, model: str, *, api_key_env: str | None = None, temperature: float = 0.0,
                 max_tokens: int = 2048, timeout_s: float = 120.0, retries: int = 3, backoff_s: float = 1.0,
                 concurrency: int = 4, seed: int | None = 0) -> None:
        if not re.match(r"^https?://", base_url or ""):
            raise ValueError(f"openai VQA backend: base_url must start with http:// or https://, "
                             f"got {redact(base_url)!r}")
        if not model:
            raise ValueError("openai VQA backend: --model is required")
        api_key = None
        if api_key_env:
            api_key = os.environ.get(api_key_env)
            if not api_key:
                raise ValueError(f"openai VQA backend: environment variable {api_key_env} is not set")
            register_secret(api_key)
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.temperature, self.max_tokens, self.seed = model, temperature, max_tokens, seed
        self.endpoint = JSONEndpoint(self.url, api_key, RetryPolicy(retries=retries, backoff_s=backoff_s,
                                                                    timeout_s=timeout_s))
        self.concurrency = max(1, int(concurrency))

    @property
    def fingerprint(self) -> str:
        """Endpoint, model and sampling settings."""
        return f"openai:{self.url}:{self.model}:t={self.temperature}:max={self.max_tokens}:seed={self.seed}"

    def _payload(self, req: VQARequest) -> dict[str, Any]:
        content = [{"type": "image_url", "image_url": {"url": image_data_url(req.image)}},
                   {"type": "text", "text": req.prompt}]
        body: dict[str, Any] = {"model": self.model, "messages": [{"role": "user", "content": content}],
                                "temperature": self.temperature, "max_tokens": self.max_tokens}
        if self.seed is not None:
            body["seed"] = self.seed
        return body

    def _one(self, req: VQARequest) -> str:
        data = self.endpoint.post_json(self._payload(req))
        try:
            content = data["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise RuntimeError(f"malformed chat completion for {req.key} from {self.url}: "
                               f"{body_excerpt(json.dumps(data).encode('utf-8'))}") from None
        if isinstance(content, list):
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise RuntimeError(f"chat completion for {req.key} has no text content")
        return redact(content, patterns=False)

    def generate(self, requests: list[VQARequest]) -> list[str]:
        """Query the endpoint concurrently; failed requests raise :class:`VQABatchError` after the rest finish."""
        results, errors = {}, {}
        with concurrent.futures.ThreadPoolExecutor(max_workers=self.concurrency) as pool:
            futures = {pool.submit(self._one, r): i for i, r in enumerate(requests)}
            for fut in concurrent.futures.as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                except Exception as exc:  # noqa: BLE001 - isolated per request, reported to the caller
                    errors[i] = redact(f"{type(exc).__name__}: {exc}")
        if errors:
            raise VQABatchError(results, errors)
        return [results[i] for i in range(len(requests))]


@register_vqa_backend("transformers")
class TransformersBackend(VQABackend):
    """A local VLM folder, loaded offline (``local_files_only=True``; nothing is downloaded).

    Qwen3-VL folders (``model_type`` ``qwen3_vl`` / ``qwen3_vl_moe``) go through the project's torchvision-free
    loader :func:`rbencore_nav.models.loading.load_base` (``AutoModelForImageTextToText`` with an image-only
    processor, because ``AutoProcessor`` builds a video processor that needs torchvision); any other model type
    uses ``AutoModelForImageTextToText`` + ``AutoProcessor`` directly.

    Args:
        model_path: Folder with ``config.json``, weights and processor files.
        max_new_tokens: Generation cap.
        temperature: 0 means greedy decoding.
        device: Torch device (default: CUDA when available, else CPU).
        dtype: Torch dtype name (default: by device).
        seed: Seed for sampling (``transformers.set_seed``).
        max_pixels: Qwen3-VL image budget after resizing (one visual token per 32×32 px).
    """

    name = "transformers"

    def __init__(self, model_path: str | Path, *, max_new_tokens: int = 1024, temperature: float = 0.0,
                 device: str | None = None, dtype: str | None = None, seed: int = 0,
                 max_pixels: int = 1280 * 32 * 32) -> None:
        self.path = Path(model_path).expanduser()
        if not self.path.is_dir():
            raise FileNotFoundError(f"transformers VQA backend: model path {self.path} does not exist or is not a "
                                    "folder (give a local model folder; nothing is downloaded)")
        if not (self.path / "config.json").is_file():
            raise FileNotFoundError(f"transformers VQA backend: {self.path} has no config.json")
        self.max_new_tokens, self.temperature, self.seed = max_new_tokens, temperature, seed
        self.device, self.dtype, self.max_pixels = device, dtype, max_pixels
        self._model: Any = None
        self._processor: Any = None

    @property
    def fingerprint(self) -> str:
        """Model folder and generation settings."""
        return (f"transformers:{self.path.resolve()}:t={self.temperature}:max={self.max_new_tokens}:"
                f"seed={self.seed}:px={self.max_pixels}")

    def _load(self) -> None:
        import torch
        from transformers import AutoModelForImageTextToText, AutoProcessor

        from rbencore_nav.core.strict_json import load_json
        from rbencore_nav.models.weights import check_loading_info

        cfg = load_json(self.path / "config.json")
        model_type = cfg.get("model_type") if isinstance(cfg, dict) else None
        if model_type in ("qwen3_vl", "qwen3_vl_moe"):
            from rbencore_nav.models.loading import load_base

            self._model, self._processor = load_base(self.path, device=self.device, dtype=self.dtype,
                                                     max_pixels=self.max_pixels)
        else:
            device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
            self._processor = AutoProcessor.from_pretrained(self.path, local_files_only=True)
            model, info = AutoModelForImageTextToText.from_pretrained(
                self.path, local_files_only=True, dtype=self.dtype or "auto", use_safetensors=True,
                output_loading_info=True, ignore_mismatched_sizes=True)
            check_loading_info(self.path, info, type(model).__name__)
            self._model = model.to(device).eval()
        self._processor.tokenizer.padding_side = "left"
        logger.info("transformers VQA backend: %s (%s) from %s", type(self._model).__name__, model_type, self.path)

    def generate(self, requests: list[VQARequest]) -> list[str]:
        """Answer the whole batch with the local model (left-padded; greedy at temperature 0, seeded)."""
        import torch
        from transformers import set_seed

        if self._model is None:
            self._load()
        set_seed(self.seed)
        messages = [[{"role": "user", "content": [{"type": "image", "image": r.image},
                                                  {"type": "text", "text": r.prompt}]}] for r in requests]
        inputs = self._processor.apply_chat_template(messages, tokenize=True, add_generation_prompt=True,
                                                     return_dict=True, return_tensors="pt",
                                                     processor_kwargs={"padding": True})
        inputs = inputs.to(self._model.device)
        sample = self.temperature > 0
        with torch.no_grad():
            out = self._model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=sample,
                                       **({"temperature": self.temperature} if sample else {}))
        new = out[:, inputs["input_ids"].shape[1]:]
        return [str(t) for t in self._processor.batch_decode(new, skip_special_tokens=True)]
