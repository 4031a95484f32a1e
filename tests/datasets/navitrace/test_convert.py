"""NaviTrace parquet reader, the synthetic sample generator and demonstrations."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from rbencore_nav.core.records import Demonstration
from rbencore_nav.core.strict_json import iter_jsonl
from rbencore_nav.datasets.navitrace.convert import image_filename, navitrace_demos, sample_summary
from rbencore_nav.datasets.navitrace.samples import CATEGORIES, make_navitrace_samples
from rbencore_nav.evaluation.navitrace_parquet import NaviTraceSample, iter_navitrace, navitrace_files
from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS

MAPILLARY_IDS = {27, 17, 13, 2, 15, 30}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):
    return make_navitrace_samples(tmp_path_factory.mktemp("nt"), n=6, seed=3, n_test=2)


@pytest.fixture(scope="module")
def samples(dataset) -> list[NaviTraceSample]:
    return list(iter_navitrace(dataset.root, split="validation"))


def _rows(path: Path) -> list[dict]:
    return pq.read_table(path).to_pylist()


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """Copy ``src`` with ``edit(rows)`` applied, keeping the schema (or the table ``edit`` returns)."""
    table = pq.read_table(src)
    rows = table.to_pylist()
    out = edit(rows)
    new = out if isinstance(out, pa.Table) else pa.Table.from_pylist(rows, schema=table.schema)
    dst.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(new, dst)
    return dst


def test_round_trip_matches_plain_pyarrow(dataset, samples):
    rows = _rows(dataset.parquet)
    assert [s.sample_id for s in samples] == [r["sample_id"] for r in rows]
    for s, r in zip(samples, rows, strict=True):
        mask = np.array(r["segmentation_mask"], dtype=np.int64)
        assert s.segmentation_mask.dtype == np.int64 and np.array_equal(s.segmentation_mask, mask)
        img = Image.open(io.BytesIO(r["image"]["bytes"]))
        assert (s.width, s.height) == img.size == (128, 96)
        assert s.segmentation_mask.shape == (96, 128)
        assert set(np.unique(mask).tolist()) <= MAPILLARY_IDS
        assert s.embodiments == tuple(r["embodiments"]) and s.task == r["task"]
        assert s.category == tuple(r["category"]) and set(s.category) <= set(CATEGORIES)
        assert dict(s.metadata) == r["metadata"] and s.context == r["context"] and s.split == "validation"
        for emb in EMBODIMENTS:
            want = r["ground_truth"][emb]
            got = s.ground_truth[emb]
            if want is None:
                assert got is None and emb not in s.embodiments
            else:
                assert len(got) == len(want)
                for g, w in zip(got, want, strict=True):
                    np.testing.assert_array_equal(g, np.array(w, dtype=np.float64))
        assert np.array_equal(np.asarray(s.load_image()).shape, (96, 128, 3))


def test_generator_layout_is_hugging_face(dataset):
    datasets = pytest.importorskip("datasets")
    pf = pq.ParquetFile(dataset.parquet)
    assert pf.metadata.num_row_groups == 2  # 6 rows, row groups of 4: the reader streams across groups
    feats = datasets.Features.from_arrow_schema(pf.schema_arrow)
    assert type(feats["image"]).__name__ == "Image"
    assert sorted(feats["ground_truth"]) == sorted(EMBODIMENTS)
    assert set(pf.schema_arrow.field("metadata").type.names) == {
        "city", "country", "lighting_conditions", "natural_structured", "task_type", "urban_rural",
        "weather_conditions"}


def test_gt_traces_follow_the_sensible_region(samples):
    for s in samples:
        for emb in s.embodiments:
            want = 13 if emb == "Bicycle" else 15  # road / sidewalk
            for trace in s.gt_traces(emb):
                labels = {int(s.segmentation_mask[int(y), int(x)]) for x, y in trace[1:]}
                assert labels == {want}, (s.sample_id, emb, labels)
                np.testing.assert_allclose(trace[0], [64.0, 91.2])


def test_generator_is_deterministic(tmp_path, dataset):
    a = make_navitrace_samples(tmp_path / "a", n=6, seed=3, n_test=2)
    b = make_navitrace_samples(tmp_path / "b", n=6, seed=4)
    assert pq.read_table(a.parquet).equals(pq.read_table(dataset.parquet))
    for name in ("straight_forward", "noisy_gt", "noisy_gt_text"):
        assert a.preds[name].read_bytes() == dataset.preds[name].read_bytes()
    assert a.responses.read_bytes() == dataset.responses.read_bytes()
    assert not pq.read_table(b.parquet).equals(pq.read_table(a.parquet))


def test_prediction_and_response_files(dataset, samples):
    keys = [(s.sample_id, e) for s in samples for e in s.embodiments]
    straight = [r for _, r in iter_jsonl(dataset.preds["straight_forward"])]
    assert [(p["sample_id"], p["embodiment"]) for p in straight] == keys
    tr = np.array(straight[0]["trace"])
    assert np.all(tr[:, 0] == 0.5) and tr[0, 1] == 0.95 and np.all(np.diff(tr[:, 1]) < 0)
    by_key = {(s.sample_id, e): s for s in samples for e in s.embodiments}
    for _, p in iter_jsonl(dataset.preds["noisy_gt"]):
        s = by_key[(p["sample_id"], p["embodiment"])]
        gt = s.gt_traces(p["embodiment"])[0] / [s.width, s.height]
        err = np.abs(np.array(p["trace"]) - gt)
        assert err.max() < 0.06 and err.max() > 0
    text = [r for _, r in iter_jsonl(dataset.preds["noisy_gt_text"])]
    assert len(text) == len(keys) and all("[[" in t["text"] and "trace" not in t for t in text)
    resp = [r for _, r in iter_jsonl(dataset.responses)]
    assert [(r["sample_id"], r["embodiment"]) for r in resp] == keys
    joined = [r["text"] for r in resp]
    assert any("<Weather>" not in t for t in joined)
    assert any(t.count("<Plan>") == 2 for t in joined)
    assert any("<Move>" in t and "</Move>" not in t for t in joined)


def test_splits_and_hidden_ground_truth(dataset):
    files = navitrace_files(dataset.root)
    assert [split for _, split in files] == ["validation", "test"]
    test = list(iter_navitrace(dataset.root, split="test"))
    assert len(test) == 2 and all(s.split == "test" for s in test)
    assert all(v is None for s in test for v in s.ground_truth.values())
    with pytest.raises(ValueError, match=r"synthetic_test_000.*no ground truth"):
        navitrace_demos(test)
    assert len(list(iter_navitrace(dataset.root))) == 8
    single = list(iter_navitrace(dataset.parquet))
    assert [s.sample_id for s in single][:2] == ["synthetic_val_000", "synthetic_val_001"]
    with pytest.raises(ValueError, match="belongs to split 'validation'"):
        list(iter_navitrace(dataset.parquet, split="test"))


def test_demos_per_sample_and_embodiment(samples):
    prims = {(samples[0].sample_id, samples[0].embodiments[0]): {"Terrain": "flat"}}
    demos = navitrace_demos(samples, prims)
    assert len(demos) == sum(len(s.embodiments) for s in samples)
    d0 = demos[0]
    s0 = samples[0]
    assert d0.id == f"{s0.sample_id}|{s0.embodiments[0]}" and d0.domain == "navigation"
    assert d0.context.images == (f"images/{image_filename(s0)}",)
    assert d0.context.task == s0.task and d0.context.embodiment == s0.embodiments[0]
    gt = s0.gt_traces(s0.embodiments[0])[0]
    np.testing.assert_allclose(d0.action, gt / np.array([128.0, 96.0]))
    np.testing.assert_allclose(d0.action[0], [0.5, 0.95])
    assert d0.primitives == {"Terrain": "flat"} and demos[1].primitives == {}
    assert d0.meta["image_size"] == [128, 96] and d0.meta["category"] == list(s0.category)
    assert len(d0.meta["ground_truth_px"]) == len(s0.gt_traces(s0.embodiments[0]))
    for d in demos:
        assert Demonstration.from_dict(json.loads(json.dumps(d.to_dict()))) == d
    assert image_filename(samples[3]).endswith(".jpg") and image_filename(samples[0]).endswith(".png")
    assert json.loads(json.dumps(sample_summary(s0)))["width"] == 128


@pytest.mark.parametrize("case, pattern", [
    ("mask_rows", r"row 1 .*'segmentation_mask' has shape \(95, 128\)"),
    ("gt_key", r"row 0 .*'ground_truth' has unknown embodiments \['Robot Dog'\]"),
    ("embodiment", r"row 2 .*'embodiments' has unknown embodiments \['Car'\]"),
    ("image", r"row 0 .*'image' has no embedded bytes"),
    ("gt_shape", r"row 0 .*'ground_truth.Human\[0\]'"),
    ("ragged", r"row 0 .*'segmentation_mask' rows have unequal lengths"),
])
def test_bad_rows_name_file_row_and_field(tmp_path, dataset, case, pattern):
    def edit(rows):
        if case == "mask_rows":
            rows[1]["segmentation_mask"] = rows[1]["segmentation_mask"][:-1]
        elif case == "gt_key":
            schema = pq.read_schema(dataset.parquet)
            tbl = pa.Table.from_pylist(rows, schema=schema)
            gt = pa.array([{"Robot Dog": None} for _ in rows],
                          type=pa.struct([("Robot Dog", pa.list_(pa.list_(pa.list_(pa.float64()))))]))
            return tbl.set_column(schema.get_field_index("ground_truth"), "ground_truth", gt)
        elif case == "embodiment":
            rows[2]["embodiments"] = ["Human", "Car"]
        elif case == "image":
            rows[0]["image"] = {"bytes": None, "path": "elsewhere.png"}
        elif case == "gt_shape":
            rows[0]["ground_truth"]["Human"] = [[[1.0, 2.0, 3.0]]]
        elif case == "ragged":
            rows[0]["segmentation_mask"][5] = rows[0]["segmentation_mask"][5][:-1]
    bad = _rewrite(dataset.parquet, tmp_path / "data" / "validation-00000-of-00001.parquet", edit)
    with pytest.raises(ValueError, match=pattern) as exc:
        list(iter_navitrace(tmp_path))
    assert str(bad) in str(exc.value)


def test_bad_layout_errors(tmp_path, dataset):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list(iter_navitrace(tmp_path / "nope"))
    (tmp_path / "empty" / "data").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="no NaviTrace shards validation-"):
        list(iter_navitrace(tmp_path / "empty", split="validation"))
    odd = tmp_path / "odd" / "data" / "train.parquet"
    odd.parent.mkdir(parents=True)
    odd.write_bytes(dataset.parquet.read_bytes())
    with pytest.raises(ValueError, match="unexpected parquet name"):
        list(iter_navitrace(tmp_path / "odd"))
    cut = tmp_path / "cut" / "data" / "validation-00000-of-00001.parquet"
    cut.parent.mkdir(parents=True)
    pq.write_table(pq.read_table(dataset.parquet).drop_columns(["segmentation_mask"]), cut)
    with pytest.raises(ValueError, match=r"cut.*missing columns \['segmentation_mask'\]"):
        list(iter_navitrace(cut.parent.parent))


def test_make_samples_rejects_bad_n(tmp_path):
    with pytest.raises(ValueError, match="n must be >= 1"):
        make_navitrace_samples(tmp_path, n=0)
