"""A small deterministic NaviTrace-format dataset: synthetic street drawings in the real Hugging Face layout.

``make_navitrace_samples(out_dir)`` writes::

    out_dir/data/validation-00000-of-00001.parquet   (columns and struct layout of leggedrobotics/navitrace)
    out_dir/data/test-00000-of-00001.parquet         (only with n_test > 0; ground truths null, as upstream)
    out_dir/preds/straight_forward.jsonl             {"sample_id", "embodiment", "trace": [[x, y], ...]} normalised
    out_dir/preds/noisy_gt.jsonl                     GT #1 + Gaussian noise (sigma 0.01), normalised
    out_dir/preds/noisy_gt_text.jsonl                the same as raw model text: {"sample_id", "embodiment", "text"}
    out_dir/responses.jsonl                          synthetic VQA XML responses, some deliberately imperfect

Images are 128×96 (W×H) drawings: sky, buildings, road, curbs, sidewalks, vegetation. Their masks use the real
Mapillary-Vistas ids (27 Sky, 17 Building, 13 Road, 2 Curb, 15 Sidewalk, 30 Vegetation). GT traces follow the
sidewalk (Human, Legged Robot, Wheeled Robot) or the right half of the road (Bicycle), in pixels.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rbencore_nav.core.provenance import atomic_write
from rbencore_nav.core.records import write_jsonl
from rbencore_nav.metrics.navitrace.presets import EMBODIMENTS

H, W = 96, 128
SKY, BUILDING, ROAD, CURB, SIDEWALK, VEGETATION = 27, 17, 13, 2, 15, 30
COLOURS = {SKY: (135, 180, 230), BUILDING: (150, 118, 98), ROAD: (78, 78, 84), CURB: (165, 165, 160),
           SIDEWALK: (196, 192, 182), VEGETATION: (62, 138, 58)}
CATEGORIES = ("Geometric Terrain Property Assessment", "Semantic Terrain Property Assessment", "Accessibility",
              "Visibility", "Social Norms", "Dynamic Obstacle Avoidance", "Stationary Obstacle Avoidance")
TASKS = ("Follow the sidewalk to the end of the street", "Go down the road", "Continue straight along the street",
         "Walk towards the buildings ahead", "Get to the far end of the block")
CITIES = (("Zurich", "Switzerland"), ("Bern", "Switzerland"), ("Lucerne", "Switzerland"), ("Munich", "Germany"))


@dataclass(frozen=True)
class SampleFiles:
    """Paths written by :func:`make_navitrace_samples`."""

    root: Path
    parquet: Path
    preds: dict[str, Path]
    responses: Path
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable paths and counts."""
        return {"root": str(self.root), "parquet": str(self.parquet),
                "preds": {k: str(v) for k, v in self.preds.items()}, "responses": str(self.responses),
                "n_samples": self.n_samples}


@dataclass(frozen=True)
class _Scene:
    horizon: int
    vx: float
    bottom_cx: float
    road_half: float
    walk_width: float
    building_top: int

    def road_centre(self, y: np.ndarray) -> np.ndarray:
        t = (y - self.horizon) / (H - self.horizon)
        return self.vx + t * (self.bottom_cx - self.vx)

    def widths(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road half-width, curb width and sidewalk width at rows ``y`` (pixels)."""
        t = np.clip((y - self.horizon) / (H - self.horizon), 0.0, 1.0)
        return 2.0 + t * self.road_half, 0.5 + t * 2.5, 1.5 + t * self.walk_width

    def sidewalk_x(self, y: np.ndarray, side: int) -> np.ndarray:
        half, curb, walk = self.widths(y)
        return self.road_centre(y) + side * (half + curb + walk / 2.0)


def _draw(scene: _Scene, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(mask (H, W) int64, rgb (H, W, 3) uint8)`` for ``scene``."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    mask = np.full((H, W), SKY, dtype=np.int64)
    gap = np.abs(xs - scene.vx) > 10 + (scene.horizon - ys) * 0.3
    mask[(ys >= scene.building_top) & (ys < scene.horizon) & gap] = BUILDING
    below = ys >= scene.horizon
    half, curb, walk = scene.widths(ys)
    d = np.abs(xs - scene.road_centre(ys))
    mask[below] = VEGETATION
    mask[below & (d < half + curb + walk)] = SIDEWALK
    mask[below & (d < half + curb)] = CURB
    mask[below & (d < half)] = ROAD
    rgb = np.zeros((H, W, 3), dtype=np.int64)
    for label, colour in COLOURS.items():
        rgb[mask == label] = colour
    rgb += rng.integers(-6, 7, size=rgb.shape)
    return mask, np.clip(rgb, 0, 255).astype(np.uint8)


def _traces(scene: _Scene, emb: str, rng: np.random.Generator, side: int) -> list[list[list[float]]]:
    """1-2 pixel GT traces for ``emb``: sidewalk walkers or the right road half for the Bicycle."""
    ys = np.linspace(0.85 * H, scene.horizon + 4, 7)
    if emb == "Bicycle":
        half = scene.widths(ys)[0]
        lanes = [scene.road_centre(ys) + 0.5 * half]
        if rng.random() < 0.4:
            lanes.append(scene.road_centre(ys) + 0.3 * half)
    else:
        lanes = [scene.sidewalk_x(ys, side)]
        if rng.random() < 0.4:
            lanes.append(scene.sidewalk_x(ys, -side))
    start = [0.5 * W, round(0.95 * H, 2)]
    return [[start] + [[round(float(x), 2), round(float(y), 2)] for x, y in zip(xs, ys, strict=True)] for xs in lanes]


def _encode(rgb: np.ndarray, fmt: str) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format=fmt, **({"quality": 90} if fmt == "JPEG" else {}))
    return buf.getvalue()


def _make_row(i: int, rng: np.random.Generator, with_gt: bool) -> dict[str, Any]:
    scene = _Scene(horizon=int(rng.integers(30, 41)), vx=float(rng.uniform(54, 74)),
                   bottom_cx=float(W / 2 + rng.uniform(-6, 6)), road_half=float(rng.uniform(20, 28)),
                   walk_width=float(rng.uniform(16, 22)), building_top=int(rng.integers(6, 20)))
    mask, rgb = _draw(scene, rng)
    fmt = "JPEG" if i % 4 == 3 else "PNG"
    k = int(rng.integers(2, 5))
    embodiments = [e for e in EMBODIMENTS if e in set(rng.choice(EMBODIMENTS, size=k, replace=False).tolist())]
    side = 1 if rng.random() < 0.6 else -1
    gt = {e: (_traces(scene, e, rng, side) if (with_gt and e in embodiments) else None) for e in EMBODIMENTS}
    picks = rng.choice(len(CATEGORIES), size=int(rng.integers(1, 3)), replace=False)
    cats = [CATEGORIES[j] for j in sorted(picks.tolist())]
    city, country = CITIES[int(rng.integers(0, len(CITIES)))]
    meta = {"city": city, "country": country, "lighting_conditions": "Daylight",
            "natural_structured": "Structured", "task_type": "Navigation", "urban_rural": "Urban",
            "weather_conditions": ("Sunny", "Cloudy", "Overcast")[int(rng.integers(0, 3))]}
    return {"sample_id": f"synthetic_{'val' if with_gt else 'test'}_{i:03d}", "task": TASKS[int(rng.integers(0, 5))],
            "embodiments": embodiments,
            "image": {"bytes": _encode(rgb, fmt), "path": f"{i:03d}.{'jpg' if fmt == 'JPEG' else 'png'}"},
            "segmentation_mask": mask.tolist(), "ground_truth": gt, "category": cats,
            "context": "" if i % 3 else "synthetic street scene", "metadata": meta,
            "_side": side}


def _schema() -> Any:
    import pyarrow as pa

    trace_list = pa.list_(pa.list_(pa.list_(pa.float64())))
    meta_keys = ("city", "country", "lighting_conditions", "natural_structured", "task_type", "urban_rural",
                 "weather_conditions")
    schema = pa.schema([
        ("sample_id", pa.string()), ("task", pa.string()), ("embodiments", pa.list_(pa.string())),
        ("image", pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        ("segmentation_mask", pa.list_(pa.list_(pa.int64()))),
        ("ground_truth", pa.struct([(e, trace_list) for e in sorted(EMBODIMENTS)])),
        ("category", pa.list_(pa.string())), ("context", pa.string()),
        ("metadata", pa.struct([(k, pa.string()) for k in meta_keys]))])
    return schema.with_metadata({"huggingface": json.dumps({"info": {"features": _hf_features(meta_keys)}})})


def _hf_features(meta_keys: tuple[str, ...]) -> dict[str, Any]:
    """The ``datasets`` feature description stored in the schema metadata (as ``datasets`` writes it)."""
    def value(dtype: str) -> dict[str, Any]:
        return {"dtype": dtype, "_type": "Value"}

    def lst(inner: dict[str, Any]) -> dict[str, Any]:
        return {"feature": inner, "_type": "List"}

    return {"sample_id": value("string"), "task": value("string"), "embodiments": lst(value("string")),
            "image": {"_type": "Image"}, "segmentation_mask": lst(lst(value("int64"))),
            "ground_truth": {e: lst(lst(lst(value("float64")))) for e in sorted(EMBODIMENTS)},
            "category": lst(value("string")), "context": value("string"),
            "metadata": {k: value("string") for k in meta_keys}}


def write_parquet(rows: list[dict[str, Any]], path: Path) -> None:
    """Write ``rows`` as a NaviTrace-schema parquet file at ``path``, atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = _schema()
    cols = {name: [r[name] for r in rows] for name in schema.names}
    table = pa.Table.from_pydict(cols, schema=schema)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp, row_group_size=4), suffix=".parquet.tmp")


def _fmt_trace(trace: np.ndarray) -> list[list[float]]:
    return [[round(float(x), 4), round(float(y), 4)] for x, y in trace]


def _pred_lines(rows: list[dict[str, Any]], rng: np.random.Generator) -> dict[str, list[dict[str, Any]]]:
    straight = np.stack([np.full(10, 0.5), np.linspace(0.95, 0.05, 10)], axis=1)
    out: dict[str, list[dict[str, Any]]] = {"straight_forward": [], "noisy_gt": [], "noisy_gt_text": []}
    for r in rows:
        for emb in r["embodiments"]:
            out["straight_forward"].append({"sample_id": r["sample_id"], "embodiment": emb,
                                            "trace": _fmt_trace(straight)})
            gt = np.asarray(r["ground_truth"][emb][0], dtype=np.float64) / np.array([W, H])
            noisy = _fmt_trace(gt + rng.normal(0.0, 0.01, size=gt.shape))
            out["noisy_gt"].append({"sample_id": r["sample_id"], "embodiment": emb, "trace": noisy})
            pairs = ", ".join(f"[{x:.2f}, {y:.2f}]" for x, y in noisy)
            out["noisy_gt_text"].append({"sample_id": r["sample_id"], "embodiment": emb,
                                         "text": f"I will stay on the safe surface.\nTrace:\n[{pairs}]"})
    return out


_SURFACE = {"Bicycle": "the asphalt road", "Human": "the paved sidewalk", "Legged Robot": "the paved sidewalk",
            "Wheeled Robot": "the smooth paved sidewalk"}


def _response_blocks(row: dict[str, Any], emb: str) -> dict[str, str]:
    side = "right" if row["_side"] > 0 else "left"
    surface = _SURFACE[emb]
    where = "the right half of the road" if emb == "Bicycle" else f"the {side} sidewalk"
    weather = row["metadata"]["weather_conditions"].lower()
    return {
        "Terrain": f"The ground is {surface}, which is flat and even. A low curb separates the road from the "
                   "sidewalks, and strips of grass border the sidewalks.",
        "Obstacles": "The curbs and the grass strips must not be crossed. The buildings ahead bound the street.",
        "Affordances": f"Region: {surface.capitalize()}\nAffordances: Smooth and continuous, suitable for steady "
                       "motion.\n\nRegion: Grass strip\nAffordances: Soft and uneven, to be avoided.",
        "Plan": f"Step 1: Move onto {where}.\nStep 2: Follow it towards the buildings.\n"
                "Step 3: Stop where the street meets the horizon.",
        "Move": f"Move forward, bearing slightly {side} at first, then straight ahead.",
        "Social": "Keep to the usual side and leave room for others travelling in the opposite direction.",
        "Counterfactuals": "Action: Cross onto the grass\nConsequence: Slow, uneven progress off the intended "
                           f"surface.\n\nAction: Leave {where}\nConsequence: Conflict with other traffic.",
        "Weather": f"The sky looks {weather} and the light is even; the ground appears dry.",
    }


def _response_text(row: dict[str, Any], emb: str, k: int) -> str:
    """The XML response; every 7th-class index gets one defect (missing, unclosed, repeated, fenced, case)."""
    blocks = _response_blocks(row, emb)
    defect = k % 7
    if defect == 1:
        blocks.pop("Weather")
    parts = []
    for name, text in blocks.items():
        open_t, close_t = (f"<{name.lower()}>", f"</{name.lower()}>") if (defect == 4 and name == "Social") \
            else (f"<{name}>", f"</{name}>")
        parts.append(f"{open_t}\n{text}\n" + ("" if (defect == 3 and name == "Move") else close_t))
        if defect == 5 and name == "Plan":
            parts.append("<Plan>\nStep 1: A second, ignored plan.\n</Plan>")
    body = "\n\n".join(parts)
    if defect == 6:
        body = f"Here is my reasoning about the path.\n```xml\n{body}\n```\nI hope this helps."
    return body


def make_navitrace_samples(out_dir: str | Path, n: int = 8, seed: int = 0, n_test: int = 0) -> SampleFiles:
    """Write the synthetic NaviTrace sample set (see module docstring); deterministic in ``(n, seed, n_test)``.

    Args:
        out_dir: Output folder (created).
        n: Number of validation samples.
        seed: RNG seed.
        n_test: Number of test-split samples (ground truths null), written only when > 0.

    Returns:
        The written paths.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    out = Path(out_dir)
    rng = np.random.default_rng(seed)
    rows = [_make_row(i, rng, with_gt=True) for i in range(n)]
    parquet = out / "data" / "validation-00000-of-00001.parquet"
    write_parquet(rows, parquet)
    if n_test > 0:
        write_parquet([_make_row(i, rng, with_gt=False) for i in range(n_test)],
                       out / "data" / "test-00000-of-00001.parquet")
    preds = {}
    for name, lines in _pred_lines(rows, rng).items():
        preds[name] = out / "preds" / f"{name}.jsonl"
        write_jsonl(preds[name], lines)
    pairs = [(r, e) for r in rows for e in r["embodiments"]]
    responses = out / "responses.jsonl"
    write_jsonl(responses, ({"sample_id": r["sample_id"], "embodiment": e, "text": _response_text(r, e, k),
                             "source": "synthetic template (make_navitrace_samples)"}
                            for k, (r, e) in enumerate(pairs)))
    return SampleFiles(root=out, parquet=parquet, preds=preds, responses=responses, n_samples=n)
