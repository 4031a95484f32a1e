"""Bad recipe inputs through the CLI (``train``, ``refine``, ``check-model``, ``predict``, ``sim``): every case exits 2
with one line on stderr that names the file (or the ``--set`` argument / option) and the key; no traceback, and
nothing runs (the config is checked before any data, model or output work)."""

from __future__ import annotations

from pathlib import Path

import pytest

BASE_YAML = "# a recipe config of the corpus\n"

# (id, YAML text appended to a valid config, dotted key the message must name, line the message must name)
YAML_CASES = [
    ("bool-typo", "predict: {action_forcing: ture}\n", "predict.action_forcing", 2),
    ("int-given-float", "refine: {k: 2.7}\n", "refine.k", 2),
    ("list-given-string", "data: {primitives: Plan}\n", "data.primitives", 2),
    ("primitives-string", "pretrain: {paired_primitives: Driving Plan}\n", "pretrain.paired_primitives", 2),
    ("int-given-bool", "model: {lora_r: true}\n", "model.lora_r", 2),
    ("k-zero", "refine: {k: 0}\n", "refine.k", 2),
    ("k-negative", "refine: {k: -3}\n", "refine.k", 2),
    ("k-string", "refine: {k: many}\n", "refine.k", 2),
    ("k-quoted-number", "refine: {k: '8'}\n", "refine.k", 2),
    ("temperature-zero", "refine: {temperature: 0}\n", "refine.temperature", 2),
    ("temperature-negative", "refine: {temperature: -0.5}\n", "refine.temperature", 2),
    ("d-above-one", "warmstart: {d: 1.5}\n", "warmstart.d", 2),
    ("d-negative", "warmstart: {d: -0.1}\n", "warmstart.d", 2),
    ("m-zero", "warmstart: {m: 0}\n", "warmstart.m", 2),
    ("shuffle-int", "warmstart: {shuffle: 1}\n", "warmstart.shuffle", 2),
    ("warm-steps-negative", "warmstart: {steps: -5}\n", "warmstart.steps", 2),
    ("lr-zero", "train: {lr: 0}\n", "train.lr", 2),
    ("lr-negative", "train: {lr: -1.0e-4}\n", "train.lr", 2),
    ("lr-quoted", "train: {lr: '1e-4'}\n", "train.lr", 2),
    ("lr-nan", "train: {lr: .nan}\n", "train.lr", 2),
    ("epochs-zero", "train: {epochs: 0}\n", "train.epochs", 2),
    ("epochs-inf", "train: {epochs: .inf}\n", "train.epochs", 2),
    ("batch-zero", "train: {batch_size: 0}\n", "train.batch_size", 2),
    ("grad-accum-zero", "train: {grad_accum: 0}\n", "train.grad_accum", 2),
    ("max-steps-zero", "train: {max_steps: 0}\n", "train.max_steps", 2),
    ("max-steps-minus-two", "train: {max_steps: -2}\n", "train.max_steps", 2),
    ("budget-negative", "train: {time_budget_s: -1}\n", "train.time_budget_s", 2),
    ("warmup-negative", "train: {warmup_steps: -1}\n", "train.warmup_steps", 2),
    ("group-by-length-text", "train: {group_by_length: yes please}\n", "train.group_by_length", 2),
    ("weighting-choice", "refine: {weighting: exact}\n", "refine.weighting", 2),
    ("malformed-choice", "refine: {malformed: drop}\n", "refine.malformed", 2),
    ("refine-tokens-zero", "refine: {max_new_tokens: 0}\n", "refine.max_new_tokens", 2),
    ("refine-batch-float", "refine: {batch_size: 1.5}\n", "refine.batch_size", 2),
    ("predict-batch-zero", "predict: {batch_size: 0}\n", "predict.batch_size", 2),
    ("predict-tokens-text", "predict: {max_new_tokens: many}\n", "predict.max_new_tokens", 2),
    ("forcing-quoted", "predict: {action_forcing: 'true'}\n", "predict.action_forcing", 2),
    ("domain-choice", "model: {}\ndata: {domain: flying}\n", "data.domain", 3),
    ("dev-fraction", "data: {highway_dev_fraction: 1.2}\n", "data.highway_dev_fraction", 2),
    ("max-train-negative", "data: {max_train: -1}\n", "data.max_train", 2),
    ("heads-zero", "model: {tiny_heads: 0}\n", "model.tiny_heads", 2),
    ("pixels-order", "model: {min_pixels: 8192, max_pixels: 4096}\n", "model.min_pixels", 2),
    ("hidden-heads", "model: {tiny_hidden: 64, tiny_heads: 5}\n", "model.tiny_hidden", 2),
    ("base-path-list", "model: {base_path: [a]}\n", "model.base_path", 2),
    ("embeddings-quoted", "model: {train_embeddings: 'true'}\n", "model.train_embeddings", 2),
    ("metrics-empty", "eval: {metrics: []}\n", "eval.metrics", 2),
    ("metrics-string", "eval: {metrics: uniad}\n", "eval.metrics", 2),
    ("metrics-numbers", "eval: {metrics: [1, 2]}\n", "eval.metrics", 2),
    ("metrics-unknown-preset", "eval: {metrics: [uniad, l2_everywhere]}\n", "eval.metrics", 2),
    ("baselines-unknown", "baselines: [foo]\n", "baselines", 2),
    ("baselines-string", "baselines: noreason\n", "baselines", 2),
    ("seed-negative", "seed: -1\n", "seed", 2),
    ("seed-float", "seed: 1.0\n", "seed", 2),
    ("name-number", "name: 12\n", "name", 2),
    ("name-null", "name:\n", "name", 2),
    ("pretrain-lr", "pretrain: {lr: 0}\n", "pretrain.lr", 2),
    ("pretrain-block", "pretrain: {block_size: 1}\n", "pretrain.block_size", 2),
    ("closed-loop-episodes", "closed_loop: {episodes: 0}\n", "closed_loop.episodes", 2),
    ("closed-loop-duration", "closed_loop: {duration_s: -2}\n", "closed_loop.duration_s", 2),
    ("unknown-key", "refine: {kk: 3}\n", "refine.kk", 2),
    ("unknown-key-suggests", "refine: {temprature: 0.7}\n", "refine.temprature", 2),
    ("unknown-section", "reifne: {k: 3}\n", "reifne", 2),
    ("section-not-mapping", "refine: 3\n", "refine", 2),
    ("duplicate-key", "refine:\n  k: 3\n  k: 4\n", "refine.k", 4),
    ("duplicate-section", "refine: {k: 3}\nrefine: {k: 4}\n", "refine", 3),
    ("extra-primitive-no-tag", "data: {extra_primitives: [{name: X}]}\n", "data.extra_primitives", 2),
    ("unknown-top-level-later", "model: {}\npretrain: {}\nwarmstart: {}\nextra: 1\n", "extra", 5),
    ("primitive-not-mapping", "data: {extra_primitives: [Weather]}\n", "data.extra_primitives", 2),
    ("metrics-repeated", "predict: {}\neval: {metrics: [uniad, uniad]}\n", "eval.metrics", 3),
]

# A second block: cases written in block style so the reported line is a later one.
BLOCK_CASES = [
    ("block-k", "refine:\n  temperature: 1.0\n  k: 2.7\n", "refine.k", 4),
    ("block-forcing", "predict:\n  batch_size: 4\n  action_forcing: ture\n", "predict.action_forcing", 4),
    ("block-extra-primitive", "data:\n  extra_primitives:\n    - {name: W, tag: '<W?>', colour: red}\n",
     "data.extra_primitives", 3),
]

SYNTAX_CASES = [
    ("unclosed-flow", "refine: {k: [3}\n"),
    ("tab-indent", "refine:\n\tk: 3\n"),
    ("bad-indent", "refine:\n  k: 3\n   temperature: 1\n"),
    ("unclosed-quote", "name: 'corpus\n"),
]

SET_CASES = [
    ("predict.action_forcing=ture", "predict.action_forcing"),
    ("refine.k=2.7", "refine.k"),
    ("data.primitives=Plan", "data.primitives"),
    ("model.lora_r=true", "model.lora_r"),
    ("refine.k=0", "refine.k"),
    ("refine.temperature=0", "refine.temperature"),
    ("warmstart.d=2", "warmstart.d"),
    ("train.lr=-1", "train.lr"),
    ("train.lr=nan", "train.lr"),
    ("refine.kk=3", "refine.kk"),
    ("refin.k=3", "refin.k"),
    ("refine=3", "refine"),
    ("refine.k", "refine.k"),
    ("refine.k=[1", "refine.k"),
    ("train.max_steps=0", "train.max_steps"),
    ("eval.metrics=[]", "eval.metrics"),
    ("baselines=[x]", "baselines"),
    ("seed=abc", "seed"),
    ("data.domain=air", "data.domain"),
    ("predict.batch_size=0", "predict.batch_size"),
    ("closed_loop.episodes=0.5", "closed_loop.episodes"),
    ("data.train=", "data.train"),
]


@pytest.fixture
def base_yaml(tmp_path: Path) -> Path:
    path = tmp_path / "base.yaml"
    path.write_text(BASE_YAML)
    return path


def _command(kind: str, cfg: Path, tmp: Path, sets: list[str]) -> list[str]:
    flags = [x for s in sets for x in ("--set", s)]
    if kind == "train":
        return ["train", "--stage", "warmstart", "--config", cfg, *flags, "--run-dir", tmp / "run",
                "--data-root", tmp / "cache"]
    if kind == "refine":
        return ["refine", "--config", cfg, *flags, "--warm-run", tmp / "warm", "--run-dir", tmp / "run",
                "--data-root", tmp / "cache"]
    return ["check-model", "--config", cfg, *flags]


def _assert_refused(res, *names: object) -> None:
    assert res.rc == 2, (res.rc, res.err)
    assert "Traceback" not in res.err and res.err.count("\n") == 1, res.err
    for name in names:
        assert str(name) in res.err, (name, res.err)


def _nothing_written(tmp: Path) -> None:
    assert not (tmp / "run").exists() and not (tmp / "cache").exists()


@pytest.mark.parametrize("kind", ["train", "refine", "check-model"])
@pytest.mark.parametrize(("text", "key", "line"), [c[1:] for c in YAML_CASES + BLOCK_CASES],
                         ids=[c[0] for c in YAML_CASES + BLOCK_CASES])
def test_bad_yaml_value_names_file_line_and_key(cli, tmp_path: Path, kind: str, text: str, key: str,
                                                 line: int | None) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(BASE_YAML + text)
    res = cli(*_command(kind, cfg, tmp_path, []))
    _assert_refused(res, cfg, key)
    if line is not None:
        assert f"{cfg}:{line}:" in res.err, res.err
    _nothing_written(tmp_path)


@pytest.mark.parametrize("kind", ["train", "refine"])
@pytest.mark.parametrize("text", [c[1] for c in SYNTAX_CASES], ids=[c[0] for c in SYNTAX_CASES])
def test_yaml_syntax_error_names_file_and_line(cli, tmp_path: Path, kind: str, text: str) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(BASE_YAML + text)
    res = cli(*_command(kind, cfg, tmp_path, []))
    _assert_refused(res, f"{cfg}:", "YAML syntax error")
    _nothing_written(tmp_path)


@pytest.mark.parametrize("kind", ["train", "refine", "check-model"])
@pytest.mark.parametrize(("override", "key"), SET_CASES, ids=[c[0] for c in SET_CASES])
def test_bad_set_names_the_argument_and_key(cli, tmp_path: Path, base_yaml: Path, kind: str, override: str,
                                            key: str) -> None:
    res = cli(*_command(kind, base_yaml, tmp_path, [override]))
    _assert_refused(res, f"--set {override}", key)
    _nothing_written(tmp_path)


def test_set_is_checked_after_a_valid_file_and_wins(cli, tmp_path: Path, base_yaml: Path) -> None:
    ok = cli("train", "--config", base_yaml, "--set", "refine.k=3", "--set", "refine.k=4", "--show-config")
    assert ok.rc == 0 and 'refine.k = 4  # [--set refine.k=4]' in ok.out
    res = cli(*_command("train", base_yaml, tmp_path, ["refine.k=3", "refine.k=2.7"]))
    _assert_refused(res, "--set refine.k=2.7", "refine.k")


@pytest.mark.parametrize(("args", "names"), [
    (["train", "--run-dir", "RUN"], ["--stage", "warmstart", "bootstrap", "noreason"]),
    (["train", "--stage", "warmstart"], ["--run-dir"]),
    (["train", "--stage", "bootstrap", "--run-dir", "RUN"], ["--refined"]),
    (["train", "--stage", "bootstrap", "--run-dir", "RUN", "--refined", "NOPE"], ["--refined", "NOPE"]),
    (["train", "--stage", "warmstart", "--run-dir", "FILE/run"], ["--run-dir", "FILE", "regular file"]),
    (["train", "--stage", "fly", "--run-dir", "RUN"], ["--stage", "fly"]),
    (["refine", "--run-dir", "RUN"], ["--warm-run"]),
    (["refine", "--warm-run", "NOPE", "--run-dir", "RUN"], ["--warm-run", "NOPE"]),
    (["refine", "--warm-run", "EMPTY", "--run-dir", "RUN"], ["EMPTY", "adapter"]),
    (["refine", "--warm-run", "EMPTY", "--run-dir", "FILE/run"], ["--run-dir", "FILE"]),
    (["train", "--config", "NOPE", "--stage", "all", "--run-dir", "RUN"], ["NOPE", "cannot read"]),
    (["train", "--config", "BINARY", "--stage", "all", "--run-dir", "RUN"], ["BINARY", "UTF-8"]),
    (["train", "--config", "LIST", "--stage", "all", "--run-dir", "RUN"], ["LIST", "mapping"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "NOPE", "--out", "OUT"], ["--demos", "NOPE"]),
    (["predict", "--run-dir", "NOPE", "--demos", "FILE", "--out", "OUT"], ["--run-dir", "NOPE"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "FILE", "--out", "FILE/out"], ["--out", "FILE"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "FILE", "--out", "OUT", "--batch-size", "0"], ["--batch-size"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "FILE", "--out", "OUT", "--batch-size", "2.5"], ["--batch-size"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "FILE", "--out", "OUT", "--limit", "-1"], ["--limit"]),
    (["predict", "--run-dir", "EMPTY", "--demos", "FILE", "--out", "OUT", "--max-new-tokens", "0"],
     ["--max-new-tokens"]),
    (["sim", "closed-loop", "--episodes", "0", "--out", "OUT"], ["--episodes"]),
    (["sim", "closed-loop", "--duration", "-1", "--out", "OUT"], ["--duration"]),
    (["sim", "closed-loop", "--duration", "nan", "--out", "OUT"], ["--duration"]),
    (["sim", "closed-loop", "--seed", "-1", "--out", "OUT"], ["--seed"]),
    (["sim", "closed-loop", "--strips", "x", "--out", "OUT"], ["--strips"]),
    (["eval", "--max-invalid-frac", "-1"], ["--max-invalid-frac"]),
    (["eval", "--max-invalid-frac", "1.5"], ["--max-invalid-frac"]),
    (["check-model", "--config", "BASE", "--gpus", "0"], ["--gpus"]),
    (["check-model", "--config", "BASE", "--gpu-memory", "-8"], ["--gpu-memory"]),
    (["convert", "highway", "--out", "OUT", "--episodes", "0"], ["--episodes"]),
    (["convert", "highway", "--out", "OUT", "--workers", "0"], ["--workers"]),
    (["convert", "highway", "--out", "OUT", "--steps", "1.5"], ["--steps"]),
    (["convert", "nuscenes", "--annotations", "FILE", "--out", "OUT", "--limit", "0"], ["--limit"]),
    (["convert", "nuscenes", "--annotations", "FILE", "--out", "OUT", "--seed", "-3"], ["--seed"]),
    (["convert", "navitrace", "--out", "OUT", "--temperature", "-1"], ["--temperature"]),
    (["convert", "navitrace", "--out", "OUT", "--timeout", "0"], ["--timeout"]),
    (["convert", "navitrace", "--out", "OUT", "--batch-size", "0"], ["--batch-size"]),
    (["convert", "navitrace", "--out", "OUT", "--retries", "-1"], ["--retries"]),
], ids=lambda v: " ".join(v) if isinstance(v, list) and v and v[0] in (
    "train", "refine", "predict", "sim", "eval", "check-model", "convert") else None)
def test_bad_options_name_the_option(cli, tmp_path: Path, base_yaml: Path, args: list[str], names: list[str]
                                     ) -> None:
    (tmp_path / "FILE").write_text("{}\n")
    (tmp_path / "EMPTY").mkdir()
    (tmp_path / "BINARY").write_bytes(b"\xff\xfe\x00binary")
    (tmp_path / "LIST").write_text("- a\n- b\n")
    subst = {"RUN": tmp_path / "run", "NOPE": tmp_path / "NOPE", "FILE": tmp_path / "FILE",
             "EMPTY": tmp_path / "EMPTY", "BINARY": tmp_path / "BINARY", "LIST": tmp_path / "LIST",
             "OUT": tmp_path / "out", "BASE": base_yaml}

    def fill(a: str) -> str:
        head, _, tail = a.partition("/")
        return str(subst[head]) + ("/" + tail if tail else "") if head in subst else a

    res = cli(*[fill(a) for a in args])
    assert res.rc == 2, (res.rc, res.err)
    assert "Traceback" not in res.err
    for name in names:
        assert fill(name) in res.err, (name, res.err)
    assert not (tmp_path / "run").exists() and not (tmp_path / "out").exists()
