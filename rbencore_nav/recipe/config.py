"""Recipe configuration: documented dataclasses composed from YAML, with dotted overrides, validated strictly.

A config file is a YAML mapping with the sections below; every field has a ``help`` text, a type and, where it
matters, a range or a set of choices (``rbencore-nav train --show-config`` prints them with the resolved values).
Validation never coerces: ``action_forcing: ture`` is an error (not False), ``refine.k: 2.7`` is an error (not 2),
a string where a list belongs is an error, and a boolean is not an integer. An integer is accepted where a number
(float) belongs. Unknown keys and duplicate keys are errors. Every error is a :class:`ConfigError` naming the YAML
file and line (or the ``--set`` argument) and the dotted key.

YAML scalars follow YAML 1.1 (``yes`` / ``no`` are booleans) except that exponent numbers without a dot (``1e-4``)
are numbers, as in YAML 1.2.

Example:
    cfg = load_config("configs/tiny_highway.yaml", overrides=["refine.k=8", "train.epochs=2"])
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


def _f(default: Any, help: str, **check: Any) -> Any:  # noqa: A002 - mirrors dataclasses.field(metadata={"help": ...})
    """A field with its help text and its checks: ``ge`` / ``gt`` / ``le`` (range), ``choices``, ``items``
    (element kind of a list: ``"str"`` or ``"primitive"``), ``nonempty`` (a list), ``or_values`` (values allowed
    besides the range, e.g. ``-1``)."""
    meta = {"help": help, **check}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


PRIMITIVE_KEYS = ("name", "tag", "style", "description")


@dataclass(frozen=True)
class DataConfig:
    domain: str = _f("driving", "'driving' or 'navigation'", choices=("driving", "navigation"))
    source: str = _f("highway", "where demonstrations come from: 'highway' (generated), 'nuscenes-sample' "
                     "(bundled Agent-Driver-format sample), 'navitrace-sample' (bundled NaviTrace parquet + "
                     "precomputed VQA), or 'jsonl' (train/val paths below)",
                     choices=("highway", "nuscenes-sample", "navitrace-sample", "jsonl"))
    train: str = _f("", "train demonstrations JSONL (source 'jsonl')")
    val: str = _f("", "evaluation demonstrations JSONL (source 'jsonl')")
    split: str = _f("", "NaviTrace scene split (split.json of `convert navitrace --holdout`; source 'jsonl'): "
                    "data.train holds every demonstration, the split's train side trains and its test side is "
                    "evaluated (data.val stays empty)")
    eval_gt: str = _f("", "planning eval bundle / reference GT folder, or NaviTrace parquet folder")
    allow_external_paths: bool = _f(False, "source 'jsonl': accept image paths that resolve outside the JSONL "
                                    "file's folder (refused by default)")
    primitives: list = _f([], "restrict to these primitive names (empty = all of the domain)", items="str")
    extra_primitives: list = _f([], "user primitives: list of {name, tag, style, description}", items="primitive")
    highway_episodes: int = _f(24, "highway: number of episodes to simulate", ge=1)
    highway_steps: int = _f(40, "highway: 2 Hz steps recorded per episode", ge=1)
    highway_seed: int = _f(0, "highway: world seed (which episodes are simulated); independent of the training seed, "
                           "so training seeds compare on one world", ge=0)
    highway_dev_fraction: float = _f(0.25, "highway: fraction of episodes held out as the dev split (iterate on it)",
                                     ge=0.0, le=1.0)
    highway_test_fraction: float = _f(0.0, "highway: fraction of episodes (the last ones) held out as the test split "
                                      "(score it once per final configuration)", ge=0.0, le=1.0)
    eval_split: str = _f("dev", "highway: the held-out split the recipe evaluates ('dev' while iterating, 'test' "
                         "once per final configuration)", choices=("dev", "test"))
    action_format: str = _f("metres", "how the model writes a driving action: 'metres' (the paper's AV format) or "
                            "'cv_offset' (each waypoint minus the constant-velocity extrapolation of the context's "
                            "velocity; parsed back to metres)", choices=("metres", "cv_offset"))
    max_train: int = _f(0, "cap on training demonstrations (0 = all)", ge=0)
    max_val: int = _f(0, "cap on evaluation demonstrations (0 = all)", ge=0)


@dataclass(frozen=True)
class ModelConfig:
    base_path: str = _f("", "local checkpoint folder (Qwen3-VL 2B/4B/8B/30B-A3B); empty = build the tiny model")
    tiny_hidden: int = _f(64, "tiny model: text hidden size", ge=1)
    tiny_layers: int = _f(2, "tiny model: text layers", ge=1)
    tiny_vocab: int = _f(512, "tiny model: BPE vocabulary size", ge=1)
    tiny_heads: int = _f(4, "tiny model: attention heads (hidden / heads dims each; 2 is faster on CPU)", ge=1)
    tiny_seed: int = _f(0, "tiny model: seed of its random initialisation and language pretraining (independent of the "
                        "training seed: one base serves every seed, as one pretrained checkpoint would)", ge=0)
    tiny_tag_tokens: bool = _f(False, "tiny model: each primitive tag is one token (a trace's structure is then one "
                               "decision per primitive)")
    lora_r: int = _f(8, "LoRA rank", ge=1)
    lora_alpha: int = _f(16, "LoRA alpha", ge=1)
    train_embeddings: bool = _f(False, "also train the text embeddings and LM head in full (peft modules_to_save); "
                                "needed for a tiny random-init base, leave off for real checkpoints")
    min_pixels: int = _f(32 * 32, "image processor lower pixel bound", ge=1)
    max_pixels: int = _f(64 * 64, "image processor upper pixel bound (explicit budget)", ge=1)


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = _f(0, "tiny base only: causal-LM steps on the domain's plain texts before the recipe (0 = off; "
                    "never for real checkpoints)", ge=0)
    batch_size: int = _f(16, "tiny base pretraining: blocks per step", ge=1)
    lr: float = _f(3e-3, "tiny base pretraining: peak learning rate", gt=0.0)
    block_size: int = _f(256, "tiny base pretraining: tokens per block", ge=2)
    paired_primitives: list = _f([], "tiny base pretraining: primitives that describe the motion (e.g. Driving Plan), "
                                 "each also shown followed by its demonstration's action list", items="str")


@dataclass(frozen=True)
class WarmstartConfig:
    d: float = _f(0.5, "reasoning dropout rate (each primitive dropped with probability d)", ge=0.0, le=1.0)
    m: int = _f(4, "warmstart traces per demonstration (paper: AV 32, navigation 8)", ge=1)
    shuffle: bool = _f(False, "shuffle primitive order per trace (canonical order otherwise)")
    steps: int = _f(0, "optimizer steps of the warm start (0 = train.max_steps); it trains prior AND posterior on M "
                    "traces per demonstration, so it usually gets more steps than the single-format stages, which "
                    "all share train.max_steps", ge=0)


@dataclass(frozen=True)
class TrainConfig:
    epochs: float = _f(1.0, "training epochs", gt=0.0)
    lr: float = _f(2e-4, "learning rate (tiny random models need ~1e-2)", gt=0.0)
    batch_size: int = _f(8, "per-device batch size", ge=1)
    grad_accum: int = _f(1, "gradient accumulation steps", ge=1)
    max_steps: int = _f(-1, "stop after this many optimizer steps (-1 = epochs decide)", ge=1, or_values=(-1,))
    time_budget_s: float = _f(0.0, "stop training after this many seconds (0 = no limit); baselines share it",
                              ge=0.0)
    group_by_length: bool = _f(True, "batch rows of similar token length (less padding)")
    warmup_steps: float = _f(0.0, "learning-rate warmup steps (< 1: fraction of training)", ge=0.0)
    gradient_checkpointing: bool = _f(False, "activation checkpointing of every decoder layer (transformers, "
                                      "non-reentrant): the same loss and gradients, a fraction of the activation "
                                      "memory, ~30 % more compute; on for the real-model configs")
    save_steps: int = _f(0, "save a resumable checkpoint (adapter, optimizer, scheduler, RNG state) every this many "
                         "optimizer steps into RUN_DIR/checkpoint-<step>; re-running an interrupted stage resumes "
                         "from the latest (0 = no checkpoints)", ge=0)
    save_total_limit: int = _f(2, "keep only the newest this many checkpoints (0 = all)", ge=0)
    logging_steps: int = _f(10, "loss logging period in optimizer steps", ge=1)
    report_to: str = _f("none", "also log to 'tensorboard' (RUN_DIR/runs) or 'wandb' (needs the package installed)",
                        choices=("none", "tensorboard", "wandb"))


@dataclass(frozen=True)
class RefineConfig:
    k: int = _f(16, "posterior samples per demonstration (paper: AV 16, navigation 4)", ge=1)
    temperature: float = _f(1.0, "posterior sampling temperature (paper: 1.0, navigation 0.7)", gt=0.0)
    max_new_tokens: int = _f(256, "cap on generated reasoning tokens per candidate", ge=1)
    batch_size: int = _f(16, "demonstrations per batched posterior-sampling call (the unit of resume; part of "
                         "the run's identity)", ge=1)
    max_rows_per_pass: int = _f(0, "cap on sequences (demos x K) sampled together in one decode pass: the call's "
                                "batch_size x K rows are split into passes of at most this many, with the same "
                                "records whatever the split (0 = automatic: all rows on CPU, as many as the free GPU "
                                "memory holds on CUDA)", ge=0)
    weighting: str = _f("joint", "importance weights: 'joint' (exact, p(Z,A|C)/q(Z|C,A)) or 'action' (ablation: "
                        "log p(A|C,Z) only)", choices=("joint", "action"))
    malformed: str = _f("keep", "malformed candidates: 'keep' (exact SIR, weighed as sampled) or 'reject' "
                        "(zero weight; a demo without any well-formed candidate falls back to exact weights, "
                        "counted)", choices=("keep", "reject"))


@dataclass(frozen=True)
class PredictConfig:
    max_new_tokens: int = _f(384, "cap on generated tokens (reasoning + action)", ge=1)
    batch_size: int = _f(16, "generation batch size (on CUDA lowered to what the free GPU memory holds, logged)",
                         ge=1)
    action_forcing: bool = _f(False, "also predict with action forcing (answer the action directly)")


@dataclass(frozen=True)
class EvalConfig:
    metrics: list = _f(["uniad", "stp3"], "registered presets the demo and studies report, the first is the headline (driving: uniad, stp3; navigation: navitrace, navitrace-strict)",
                       items="str", nonempty=True)


@dataclass(frozen=True)
class ClosedLoopConfig:
    episodes: int = _f(4, "closed-loop episodes per planner", ge=1)
    duration_s: float = _f(10.0, "closed-loop episode length (s)", gt=0.0)


BASELINES = ("noreason", "all", "random", "all_noreason", "zeroshot")


@dataclass(frozen=True)
class RecipeConfig:
    name: str = _f("recipe", "run name")
    seed: int = _f(0, "global seed (data, dropout, training, sampling, resampling)", ge=0)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    warmstart: WarmstartConfig = field(default_factory=WarmstartConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    predict: PredictConfig = field(default_factory=PredictConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    baselines: list = _f(["noreason", "all", "random", "all_noreason", "zeroshot"],
                         "baselines: noreason, all, random (the warm start), all_noreason (the all run post-trained "
                         "without reasoning, predicted with action forcing), zeroshot (the base checkpoint, native "
                         "chain-of-thought prompt); trained ones share the data and train.max_steps",
                         items="str", choices=BASELINES)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS = {"data": DataConfig, "model": ModelConfig, "pretrain": PretrainConfig, "warmstart": WarmstartConfig,
             "train": TrainConfig, "refine": RefineConfig, "predict": PredictConfig, "eval": EvalConfig,
             "closed_loop": ClosedLoopConfig}


class ConfigError(ValueError):
    """A recipe config that cannot be used; the message names the YAML file and line (or the ``--set``
    argument) and the dotted key."""


# ------------------------------------------------------------------------------------------------ YAML reading

class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that also reads ``1e-4`` (an exponent without a dot) as a number."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def _yaml_error(where: str, exc: yaml.YAMLError) -> ConfigError:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    context = getattr(exc, "context", None)
    loc = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark is not None else where
    return ConfigError(f"{loc}: YAML syntax error: {one_line(problem)}" + (f" ({context})" if context else ""))


def one_line(text: str) -> str:
    """``text`` with its lines joined by spaces."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _key_lines(node: yaml.Node, path: str, where: str, lines: dict[str, int]) -> None:
    """Record the 1-based line of every dotted key under a mapping node; refuse duplicate and non-string keys."""
    if not isinstance(node, yaml.MappingNode):
        return
    seen: set[str] = set()
    for key_node, value_node in node.value:
        line = key_node.start_mark.line + 1
        if not (isinstance(key_node, yaml.ScalarNode) and key_node.tag == "tag:yaml.org,2002:str"):
            raise ConfigError(f"{where}:{line}: {path or '<root>'}: keys must be names (text), got "
                              f"{key_node.value!r}")
        dotted = f"{path}.{key_node.value}" if path else key_node.value
        if key_node.value in seen:
            raise ConfigError(f"{where}:{line}: {dotted}: duplicate key (first at line {lines[dotted]})")
        seen.add(key_node.value)
        lines[dotted] = line
        _key_lines(value_node, dotted, where, lines)


SHIPPED_CONFIG_SUBDIR = ("share", "rbencore-nav", "configs")  # where a wheel installs configs/ (pyproject data-files)


def shipped_config_dirs() -> list[Path]:
    """Folders holding the shipped configs: ``configs/`` of the source tree (a clone or an editable install),
    then ``<prefix>/share/rbencore-nav/configs`` of an installed wheel; only the existing ones."""
    import sys
    import sysconfig

    here = Path(__file__).resolve()
    candidates = [here.parents[2] / "configs",
                  *(Path(p).joinpath(*SHIPPED_CONFIG_SUBDIR) for p in (sysconfig.get_path("data"), sys.prefix))]
    return [d for d in dict.fromkeys(candidates) if d.is_dir()]


def find_config(value: str | Path) -> Path:
    """The config file ``value`` names: an existing path as given, else a shipped config by name.

    ``nuscenes_av``, ``nuscenes_av.yaml`` and ``configs/nuscenes_av.yaml`` (outside a clone) all find the shipped
    ``nuscenes_av.yaml`` (:func:`shipped_config_dirs`). A value that is neither is returned as given, so reading
    it fails with a message naming it (and listing the shipped names).
    """
    path = Path(value)
    if path.exists() or path.parent not in (Path("."), Path("configs")):
        return path
    name = path.name if path.suffix in (".yaml", ".yml") else f"{path.name}.yaml"
    for folder in shipped_config_dirs():
        if (folder / name).is_file():
            return folder / name
    return path


def shipped_config_names() -> list[str]:
    """Names of the shipped recipe configs (for messages and ``--help``)."""
    return sorted({p.stem for d in shipped_config_dirs() for p in d.glob("*.yaml") if p.stem != "accelerate_fsdp"})


def read_config_file(path: str | Path) -> tuple[dict[str, Any], dict[str, int]]:
    """The raw mapping of a recipe YAML and the line of every dotted key.

    Raises:
        ConfigError: The file cannot be read, is not UTF-8, has a YAML syntax error, a duplicate key or a
            non-text key, or is not a mapping.
    """
    where = str(path)
    path = find_config(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: not UTF-8 text (byte {exc.start}); a recipe config is a YAML file") from None
    except OSError as exc:
        hint = f" (shipped configs by name: {', '.join(shipped_config_names())})" if shipped_config_names() else ""
        raise ConfigError(f"{where}: cannot read the config: {exc.strerror or exc}{hint}") from None
    try:
        node = yaml.compose(text, Loader=_Loader)
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    except yaml.YAMLError as exc:
        raise _yaml_error(where, exc) from None
    except RecursionError:
        raise ConfigError(f"{where}: YAML nested too deeply (a recipe config is sections of keys)") from None
    if node is None or data is None:
        return {}, {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: a recipe config must be a YAML mapping of sections, got {_what(data)}")
    lines: dict[str, int] = {}
    _key_lines(node, "", where, lines)
    return data, lines


# ------------------------------------------------------------------------------------------------- validation

_KIND = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string (text)",
         "list": "a list"}


def _what(value: Any) -> str:
    """How a YAML value reads in a message: ``the string 'ture'``, ``the number 2.7``, ``null``."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, int):
        return f"the integer {value}"
    if isinstance(value, float):
        return f"the number {value!r}"
    if isinstance(value, list):
        return f"a list ({json.dumps(value, default=str)[:60]})"
    if isinstance(value, dict):
        return "a mapping"
    return f"{type(value).__name__} {value!r}"


def _check_type(kind: str, value: Any) -> Any:
    """``value`` (an int widened to float for a number field) or a problem string."""
    ok = {"int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, (int, float)) and not isinstance(value, bool),
          "bool": isinstance(value, bool), "str": isinstance(value, str), "list": isinstance(value, list)}[kind]
    if not ok:
        hint = ""
        if kind == "str" and value is None:
            hint = ' (write "" for empty)'
        elif kind in ("int", "float") and isinstance(value, str):
            hint = " (numbers are written without quotes)"
        raise _Problem(f"expected {_KIND[kind]}, got {_what(value)}{hint}")
    if kind == "float":
        if not math.isfinite(value):
            raise _Problem(f"expected a finite number, got {value!r}")
        return float(value)
    return value


class _Problem(Exception):
    """A problem with one value (turned into a :class:`ConfigError` with its location)."""


def _check_range(meta: dict[str, Any], value: Any) -> None:
    if value in meta.get("or_values", ()):
        return
    ge, gt, le = meta.get("ge"), meta.get("gt"), meta.get("le")
    bad = (ge is not None and value < ge) or (gt is not None and value <= gt) or (le is not None and value > le)
    if bad:
        lo = f">= {ge}" if ge is not None else (f"> {gt}" if gt is not None else "")
        rng = f"in [{ge}, {le}]" if ge is not None and le is not None else (lo or f"<= {le}")
        extra = "".join(f" or {v}" for v in meta.get("or_values", ()))
        raise _Problem(f"must be {rng}{extra}, got {value!r}")


def _check_items(meta: dict[str, Any], value: list) -> list:
    kind = meta.get("items")
    for i, item in enumerate(value):
        if kind == "str" and not isinstance(item, str):
            raise _Problem(f"item {i}: expected a string (text), got {_what(item)}")
        if kind == "primitive":
            _check_primitive(i, item)
    choices = meta.get("choices")
    if choices is not None:
        unknown = [v for v in value if v not in choices]
        if unknown:
            raise _Problem(f"unknown {unknown}; valid: {', '.join(choices)}")
    if meta.get("nonempty") and not value:
        raise _Problem("must not be empty")
    if kind == "str" and len(set(value)) != len(value):
        raise _Problem(f"repeated names in {value}")
    return list(value)


def _check_primitive(i: int, item: Any) -> None:
    if not isinstance(item, dict):
        raise _Problem(f"item {i}: expected a mapping {{name, tag, style, description}}, got {_what(item)}")
    unknown = sorted(set(item) - set(PRIMITIVE_KEYS))
    if unknown:
        raise _Problem(f"item {i}: unknown keys {unknown}; valid: {', '.join(PRIMITIVE_KEYS)}")
    for key in ("name", "tag"):
        if not isinstance(item.get(key), str) or not item[key]:
            raise _Problem(f"item {i}: {key!r} must be a non-empty string, got {_what(item.get(key))}")
    for key in ("style", "description"):
        if key in item and not isinstance(item[key], str):
            raise _Problem(f"item {i}: {key!r} must be a string, got {_what(item[key])}")


def check_value(f: dataclasses.Field, value: Any) -> Any:
    """The validated value of field ``f`` (type without coercion, then range / choices / items).

    Raises:
        _Problem: What is wrong with ``value`` (the caller adds the location).
    """
    kind = f.type if isinstance(f.type, str) else f.type.__name__
    value = _check_type(kind, value)
    meta = dict(f.metadata)
    if kind == "list":
        return _check_items(meta, value)
    if "choices" in meta and value not in meta["choices"]:
        raise _Problem(f"must be one of {', '.join(repr(c) for c in meta['choices'])}, got {_what(value)}")
    if kind in ("int", "float"):
        _check_range(meta, value)
    return value


# ------------------------------------------------------------------------------------------ sources and build

DEFAULT = "default"


@dataclass(frozen=True)
class ResolvedConfig:
    """A validated config and where each dotted key's value came from (``default``, ``FILE:LINE`` or
    ``--set KEY=VALUE``)."""

    config: RecipeConfig
    sources: dict[str, str]


def field_keys() -> dict[str, dataclasses.Field]:
    """Every dotted config key and its field, in documentation order."""
    out: dict[str, dataclasses.Field] = {}
    for f in dataclasses.fields(RecipeConfig):
        if f.name in _SECTIONS:
            out.update({f"{f.name}.{g.name}": g for g in dataclasses.fields(_SECTIONS[f.name])})
        else:
            out[f.name] = f
    return out


def _suggest(key: str, valid: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _flatten(data: dict[str, Any], where: str, lines: dict[str, int]) -> dict[str, tuple[Any, str]]:
    """``{dotted key: (value, source)}`` of a raw file mapping; unknown keys and non-mapping sections refused."""
    keys = field_keys()
    out: dict[str, tuple[Any, str]] = {}

    def loc(dotted: str) -> str:
        return f"{where}:{lines[dotted]}" if dotted in lines else where

    for name, value in data.items():
        if name in _SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{loc(name)}: {name}: expected a mapping of keys (a section), got {_what(value)}")
            for sub, v in value.items():
                dotted = f"{name}.{sub}"
                if dotted not in keys:
                    valid = [k.split(".", 1)[1] for k in keys if k.startswith(name + ".")]
                    raise ConfigError(f"{loc(dotted)}: {dotted}: unknown key{_suggest(str(sub), valid)}; valid keys "
                                      f"in {name!r}: {', '.join(valid)}")
                out[dotted] = (v, loc(dotted))
        elif name in keys:
            out[name] = (value, loc(name))
        else:
            valid = [k for k in keys if "." not in k] + list(_SECTIONS)
            raise ConfigError(f"{loc(name)}: {name}: unknown key{_suggest(str(name), valid)}; valid top-level "
                              f"keys: {', '.join(valid)}")
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``(dotted key, value)`` of one ``--set KEY=VALUE`` (the value read as a YAML scalar or flow value).

    Raises:
        ConfigError: No ``=``, an unknown key, a section instead of a key, or a value that is not YAML.
    """
    where = f"--set {text}"
    if "=" not in text:
        raise ConfigError(f"{where}: must look like section.key=value (e.g. refine.k=8)")
    key, raw = (part.strip() for part in text.split("=", 1))
    _known_key(key, where)
    return key, _yaml_value(raw, key, where)


def _known_key(key: str, where: str) -> dataclasses.Field:
    """The field of dotted ``key``; a section or an unknown key is a :class:`ConfigError` (with a suggestion)."""
    keys = field_keys()
    if key in _SECTIONS:
        raise ConfigError(f"{where}: {key} is a section; set one of its keys ({key}.KEY=VALUE)")
    if key not in keys:
        raise ConfigError(f"{where}: {key}: unknown key{_suggest(key, list(keys))}")
    return keys[key]


def _yaml_value(raw: str, key: str, where: str) -> Any:
    """``raw`` read as a YAML scalar or flow value (how ``--set`` reads its value)."""
    try:
        return yaml.load(raw, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where}: {key}: the value is not valid YAML: "
                          f"{one_line(getattr(exc, 'problem', None) or exc)}") from None
    except RecursionError:
        raise ConfigError(f"{where}: {key}: the value is nested too deeply") from None


def _checked(dotted: str, value: Any, where: str) -> Any:
    """:func:`check_value` of one dotted key, its problem a :class:`ConfigError` naming ``where`` and the key."""
    try:
        return check_value(field_keys()[dotted], value)
    except _Problem as exc:
        raise ConfigError(f"{where}: {dotted}: {exc}") from None


def _build(values: dict[str, tuple[Any, str]]) -> RecipeConfig:
    sections: dict[str, dict[str, Any]] = {name: {} for name in _SECTIONS}
    root: dict[str, Any] = {}
    for dotted, (value, where) in values.items():
        section, _, name = dotted.rpartition(".")
        (sections[section] if section else root)[name] = _checked(dotted, value, where)
    cfg = RecipeConfig(**root, **{n: _SECTIONS[n](**kw) for n, kw in sections.items()})
    _check_across(cfg, values)
    return cfg


def config_with(cfg: RecipeConfig, changes: Mapping[str, Any], where: str) -> RecipeConfig:
    """``cfg`` with dotted keys set to new values, each checked exactly as the resolver checks a YAML or ``--set``
    value (:func:`check_value`: the type without coercion, then range / choices / items, then the checks across
    keys); the keys not named keep their values.

    Args:
        cfg: A resolved config.
        changes: ``{dotted key: value}``; a string is read as YAML, as ``--set`` reads its value (``"8"`` is the
            integer 8, ``"1"`` is the integer 1 and therefore no boolean); any other value is checked as it is.
        where: What the error messages name as the source (e.g. ``ablation refine.k=8``).

    Returns:
        The new config (``cfg`` is not changed).

    Raises:
        ConfigError: An unknown key, a value that is not valid YAML, or one the resolver refuses.
    """
    values: dict[str, tuple[Any, str]] = {}
    out = cfg
    for key, raw in changes.items():
        _known_key(key, where)
        value = _checked(key, _yaml_value(raw, key, where) if isinstance(raw, str) else raw, where)
        values[key] = (value, where)
        section, _, name = key.rpartition(".")
        out = (dataclasses.replace(out, **{section: dataclasses.replace(getattr(out, section), **{name: value})})
               if section else dataclasses.replace(out, **{name: value}))
    _check_across(out, values)
    return out


def _check_across(cfg: RecipeConfig, values: dict[str, tuple[Any, str]]) -> None:
    """Checks that involve two keys (the message names the place of the second one)."""

    def where(*dotted: str) -> str:
        for k in reversed(dotted):
            if k in values:
                return values[k][1]
        return DEFAULT

    from rbencore_nav.metrics.registry import family_for_domain, metrics_for_domain

    valid = [m.name for m in metrics_for_domain(cfg.data.domain)]
    unknown = [name for name in cfg.eval.metrics if name not in valid]
    if unknown and where("eval.metrics") != DEFAULT:  # the default (planning) list: navigation scores with navitrace
        raise ConfigError(f"{where('eval.metrics')}: eval.metrics: unknown {family_for_domain(cfg.data.domain).name} "
                          f"presets {unknown} for domain {cfg.data.domain!r}; valid: {', '.join(valid)}")
    m = cfg.model
    if m.min_pixels > m.max_pixels:
        raise ConfigError(f"{where('model.min_pixels', 'model.max_pixels')}: model.min_pixels ({m.min_pixels}) "
                          f"must be <= model.max_pixels ({m.max_pixels})")
    if m.tiny_hidden % m.tiny_heads:
        raise ConfigError(f"{where('model.tiny_hidden', 'model.tiny_heads')}: model.tiny_hidden ({m.tiny_hidden}) "
                          f"must be a multiple of model.tiny_heads ({m.tiny_heads})")


def resolve_config(path: str | Path | None = None, overrides: Sequence[str] | None = None) -> ResolvedConfig:
    """Load a recipe YAML (or the defaults when ``path`` is None), apply ``--set`` overrides and validate.

    Raises:
        ConfigError: Naming the file and line (or the ``--set`` argument) and the dotted key.
    """
    values: dict[str, tuple[Any, str]] = {}
    if path is not None:
        data, lines = read_config_file(path)
        values.update(_flatten(data, str(path), lines))
    for ov in overrides or []:
        key, value = parse_override(ov)
        values[key] = (value, f"--set {ov}")
    cfg = _build(values)
    sources = {k: values[k][1] if k in values else DEFAULT for k in field_keys()}
    return ResolvedConfig(cfg, sources)


def load_config(path: str | Path | None = None, overrides: Sequence[str] | None = None) -> RecipeConfig:
    """Load a recipe YAML (or the defaults when ``path`` is None) and apply dotted overrides (validated)."""
    return resolve_config(path, overrides).config


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (values parsed as YAML scalars) to a raw mapping (not validated)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for ov in overrides:
        if "=" not in ov:
            raise ConfigError(f"--set {ov}: must look like section.key=value")
        key, raw = ov.split("=", 1)
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {ov}: {p!r} is not a section")
        node[parts[-1]] = yaml.load(raw, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    return out


def _constraint(f: dataclasses.Field) -> str:
    meta, kind = f.metadata, f.type if isinstance(f.type, str) else f.type.__name__
    if "choices" in meta:
        return ("any of " if kind == "list" else "one of ") + "|".join(meta["choices"])
    parts = []
    if "ge" in meta:
        parts.append(f">= {meta['ge']}")
    if "gt" in meta:
        parts.append(f"> {meta['gt']}")
    if "le" in meta:
        parts.append(f"<= {meta['le']}")
    rng = " and ".join(parts) + "".join(f" or {v}" for v in meta.get("or_values", ()))
    return f"{kind}{', ' + rng if rng else ''}"


def describe_config(resolved: ResolvedConfig | None = None) -> str:
    """Every config key with its value, where the value came from, its type / range and help text.

    Without ``resolved`` the defaults are shown (for ``--show-config`` without a config).
    """
    resolved = resolved or resolve_config()
    flat = resolved.config.to_dict()
    lines = []
    for key, f in field_keys().items():
        section, _, name = key.rpartition(".")
        value = flat[section][name] if section else flat[name]
        lines.append(f"{key} = {json.dumps(value)}  # [{resolved.sources[key]}] ({_constraint(f)}) "
                     f"{f.metadata.get('help', '')}")
    return "\n".join(lines)
