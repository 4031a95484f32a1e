"""Tests for sharded, resumable refinement runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbencore_nav.core.records import ReasoningTrace
from rbencore_nav.encore.refine import refine
from rbencore_nav.encore.runner import (
    REFINE_FORMAT_VERSION,
    DistInfo,
    RefineSettings,
    dist_info,
    merge_shards,
    read_refined,
    refine_to_jsonl,
    shard_for_rank,
)
from rbencore_nav.encore.tabular import TabularModel

K, SEED = 6, 3


@pytest.fixture(scope="module")
def world():
    model = TabularModel("learned")
    demos = model.make_demos(60, seed=9)
    order = np.random.default_rng(0).permutation(len(demos))
    return model, [demos[i] for i in order]  # the "original" order is not sorted by id


class _Killed(RuntimeError):
    pass


class _DiesAfter:
    """Wraps a model and raises after ``n`` ``propose`` calls (a simulated kill); counts the demos proposed."""

    def __init__(self, model, n):
        self.m, self.left, self.proposed = model, n, 0

    def propose(self, demos, k, *, temperature, seeds):
        if self.left == 0:
            raise _Killed("simulated kill")
        self.left -= 1
        self.proposed += len(demos)
        return self.m.propose(demos, k, temperature=temperature, seeds=seeds)


def test_shard_for_rank_is_a_stable_partition(world):
    _, demos = world
    shards = [shard_for_rank(demos, r, 3) for r in range(3)]
    ids = [d.id for s in shards for d in s]
    assert sorted(ids) == sorted(d.id for d in demos) and len(ids) == len(set(ids))
    assert [d.id for d in shard_for_rank(demos[::-1], 1, 3)] == [d.id for d in shards[1]]
    assert [d.id for d in shards[0]][:2] == sorted(d.id for d in demos)[0:6:3]
    with pytest.raises(ValueError, match="0 <= rank < world_size"):
        shard_for_rank(demos, 3, 3)
    with pytest.raises(ValueError, match="duplicate demonstration ids"):
        shard_for_rank(demos + demos[:1], 0, 1)
    # chunks: sorted ids cut into chunks of 4, chunk i to rank i % 3
    ordered = sorted(d.id for d in demos)
    assert [d.id for d in shard_for_rank(demos, 1, 3, 4)] == ordered[4:8] + ordered[16:20] + ordered[28:32] + \
        ordered[40:44] + ordered[52:56]
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        shard_for_rank(demos, 0, 1, 0)


def test_dist_info_reads_launcher_environment():
    assert dist_info({}) == DistInfo(0, 1, 0)
    assert dist_info({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"}).to_dict() == \
        {"rank": 3, "world_size": 4, "local_rank": 1}
    with pytest.raises(ValueError, match="RANK='x' is not an integer"):
        dist_info({"RANK": "x", "WORLD_SIZE": "2"})
    with pytest.raises(ValueError, match="set together"):
        dist_info({"RANK": "0"})
    with pytest.raises(ValueError, match="rank=2, world_size=2"):
        dist_info({"RANK": "2", "WORLD_SIZE": "2"})


def test_world_size_one_and_two_give_the_same_merged_set(world, tmp_path):
    model, demos = world
    ids = [d.id for d in demos]
    r1 = refine_to_jsonl(demos, model, tmp_path / "ws1" / "r0.jsonl", RefineSettings(k=K, seed=SEED))
    assert r1.complete and r1.n_written == len(demos) and r1.n_resumed == 0
    shards = []
    for rank in range(2):
        path = tmp_path / "ws2" / f"r{rank}.jsonl"
        rep = refine_to_jsonl(demos, model, path, RefineSettings(k=K, seed=SEED, flush_every=7),
                              dist=DistInfo(rank, 2))
        assert rep.n_shard == (32 if rank == 0 else 28) and rep.complete  # chunks of 16: 16+16 / 16+12
        shards.append(path)
    one = merge_shards([r1.out_path], tmp_path / "m1.jsonl", ids)
    two = merge_shards(shards[::-1], tmp_path / "m2.jsonl", ids)
    assert one == two and [d["demo_id"] for d in one] == ids
    assert (tmp_path / "m1.jsonl").read_bytes() == (tmp_path / "m2.jsonl").read_bytes()
    # and equal to refining in memory
    recs = read_refined(tmp_path / "m2.jsonl", ReasoningTrace.from_dict)
    assert recs == list(refine(demos, model, K, seed=SEED))


def test_resume_after_truncation_mid_line_is_identical(world, tmp_path):
    model, demos = world
    full = tmp_path / "full.jsonl"
    refine_to_jsonl(demos, model, full, RefineSettings(k=K, seed=SEED))
    blob = full.read_bytes()
    cut = tmp_path / "cut.jsonl"
    n_lines = 23
    offset = sum(len(line) + 1 for line in blob.split(b"\n")[:n_lines]) + 17  # 17 bytes into line 24
    cut.write_bytes(blob[:offset])
    rep = refine_to_jsonl(demos, model, cut, RefineSettings(k=K, seed=SEED))
    assert (rep.n_resumed, rep.truncated_bytes, rep.n_written) == (n_lines, 17, len(demos) - n_lines)
    assert cut.read_bytes() == blob
    again = refine_to_jsonl(demos, model, cut, RefineSettings(k=K, seed=SEED))  # nothing left to do
    assert (again.n_resumed, again.n_written, again.truncated_bytes) == (len(demos), 0, 0)
    assert cut.read_bytes() == blob
    lines = [json.loads(x) for x in blob.decode().splitlines()]
    assert len({d["demo_id"] for d in lines}) == len(demos) == len(lines)


def test_resume_after_exception_and_after_cut_in_first_line(world, tmp_path):
    model, demos = world
    ref = tmp_path / "ref.jsonl"
    refine_to_jsonl(demos, model, ref, RefineSettings(k=K, seed=SEED, batch_size=4), dist=DistInfo(1, 2))
    path = tmp_path / "killed.jsonl"
    with pytest.raises(_Killed):
        refine_to_jsonl(demos, _DiesAfter(model, 3), path, RefineSettings(k=K, seed=SEED, batch_size=4),
                        dist=DistInfo(1, 2))
    assert len(path.read_text().splitlines()) == 12  # three chunks of 4 were written before the kill
    resumed = _DiesAfter(model, -1)
    rep = refine_to_jsonl(demos, resumed, path, RefineSettings(k=K, seed=SEED, batch_size=4), dist=DistInfo(1, 2))
    assert rep.n_resumed == 12 and rep.complete and path.read_bytes() == ref.read_bytes()
    assert resumed.proposed == 28 - 12  # rank 1 holds 7 chunks of 4; the 3 finished ones are not proposed again
    first = tmp_path / "first.jsonl"
    first.write_bytes(ref.read_bytes()[:40])
    rep = refine_to_jsonl(demos, model, first, RefineSettings(k=K, seed=SEED, batch_size=4), dist=DistInfo(1, 2))
    assert rep.truncated_bytes == 40 and rep.n_resumed == 0 and first.read_bytes() == ref.read_bytes()


def test_partly_written_chunk_is_proposed_again_and_completed(world, tmp_path):
    model, demos = world
    full = tmp_path / "full.jsonl"
    refine_to_jsonl(demos, model, full, RefineSettings(k=K, seed=SEED, batch_size=8))
    lines = full.read_bytes().split(b"\n")
    cut = tmp_path / "cut.jsonl"
    cut.write_bytes(b"\n".join(lines[:11]) + b"\n")  # chunk 2 (demos 8..15) holds 3 of its 8 records
    counter = _DiesAfter(model, -1)
    rep = refine_to_jsonl(demos, counter, cut, RefineSettings(k=K, seed=SEED, batch_size=8))
    assert (rep.n_resumed, rep.n_written) == (11, len(demos) - 11)
    assert counter.proposed == len(demos) - 8  # chunk 1 skipped; chunk 2 proposed again in full
    assert cut.read_bytes() == full.read_bytes()


def test_resume_refuses_foreign_records(world, tmp_path):
    model, demos = world
    path = tmp_path / "r.jsonl"
    refine_to_jsonl(demos[:10], model, path, RefineSettings(k=K, seed=SEED, batch_size=2))
    with pytest.raises(ValueError, match=r"r\.jsonl:1: .* comes from run"):
        refine_to_jsonl(demos[:10], model, path, RefineSettings(k=K, seed=SEED + 1, batch_size=2))
    with pytest.raises(ValueError, match="not in this rank's shard"):
        refine_to_jsonl(demos[:10], model, path, RefineSettings(k=K, seed=SEED, batch_size=2), dist=DistInfo(0, 2))
    text = path.read_text().splitlines()
    (tmp_path / "dup.jsonl").write_text("\n".join(text + text[:1]) + "\n")
    with pytest.raises(ValueError, match="dup.jsonl:11: demo .* appears twice"):
        refine_to_jsonl(demos[:10], model, tmp_path / "dup.jsonl", RefineSettings(k=K, seed=SEED, batch_size=2))
    with pytest.raises(ValueError, match="flush_every"):
        refine_to_jsonl(demos[:10], model, path, RefineSettings(k=K, seed=SEED, flush_every=0))


def test_merge_errors_and_missing(world, tmp_path):
    model, demos = world
    ids = [d.id for d in demos]
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    refine_to_jsonl(demos, model, a, RefineSettings(k=K, seed=SEED, batch_size=6), dist=DistInfo(0, 2))
    refine_to_jsonl(demos, model, b, RefineSettings(k=K, seed=SEED, batch_size=6), dist=DistInfo(1, 2))
    with pytest.raises(ValueError, match="duplicated"):
        merge_shards([a, b, a], tmp_path / "m.jsonl", ids)
    with pytest.raises(ValueError, match="30 of 60 demos missing"):
        merge_shards([a], tmp_path / "m.jsonl", ids)
    part = merge_shards([a], tmp_path / "m.jsonl", ids, allow_missing=True)
    assert [d["demo_id"] for d in part] == [i for i in ids if i in {d.id for d in shard_for_rank(demos, 0, 2, 6)}]
    with pytest.raises(ValueError, match="not among the expected ids"):
        merge_shards([a, b], tmp_path / "m.jsonl", ids[1:])
    c = tmp_path / "c.jsonl"
    refine_to_jsonl(demos, model, c, RefineSettings(k=K, seed=SEED + 1, batch_size=6), dist=DistInfo(1, 2))
    with pytest.raises(ValueError, match="different run configurations"):
        merge_shards([a, c], tmp_path / "m.jsonl", ids)


def test_report_and_read_refined_errors(world, tmp_path):
    model, demos = world
    path = tmp_path / "r.jsonl"
    rep = refine_to_jsonl(demos[:5], model, path, RefineSettings(k=K, seed=SEED))
    d = rep.to_dict()
    assert d["complete"] and d["n_shard"] == 5
    assert d["run"] == {"seed": SEED, "k": K, "temperature": 1.0, "batch_size": 16, "weighting": "joint",
                        "malformed": "keep", "format": REFINE_FORMAT_VERSION}
    lines = path.read_text().splitlines()
    bad = json.loads(lines[2])
    del bad["weights"]
    path.write_text("\n".join(lines[:2] + [json.dumps(bad)]) + "\n")
    with pytest.raises(ValueError, match=r"r\.jsonl:3: .*missing fields \['weights'\]"):
        read_refined(path, ReasoningTrace.from_dict)
