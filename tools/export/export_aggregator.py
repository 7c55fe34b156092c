"""Export the aggregator to ONNX, quantize it to int8, check parity and write the golden descriptors.

    python tools/export/export_aggregator.py --checkpoint RUNS/full/last.pt --out models [--cache CACHE]

Writes ``OUT/aggregator.onnx`` (fp32; input ``points`` (1, N, 6) with a dynamic N, output ``descriptor``
(1, 256)), ``OUT/aggregator.int8.onnx`` (onnxruntime ``quantize_dynamic``: QUInt8 weights, one scale per output
channel; the attention matmuls between two activations stay float), ``OUT/aggregator_golden.json`` (the
descriptors of both files on a fixed seeded input, pinned by the tests) and the ``## Aggregator`` section of
``OUT/MODEL_CARD.md`` (files, bytes, SHA-256, parameters, training record, parity; the section's history, its
``### The previous model ...`` subsections, is kept, and the text it replaces becomes the newest entry when it
described another ``aggregator.onnx``: ``--no-history`` drops both). With ``--cache``, parity is
measured on real compressed clouds (sub-maps and query clouds of 07 and 10; a cache without any is refused): the
cosine between torch, fp32 and int8 descriptors. Everything is made and checked in a temporary folder beside
``OUT`` and renamed into ``OUT`` only once the parity check and the golden descriptors are done, so a failed
export leaves ``OUT`` as it was.

    python tools/export/export_aggregator.py --checkpoint R/s0/last.pt R/s1/last.pt R/s2/last.pt --out models

with several checkpoints exports their uniform weight average (a "model soup", Wortsman et al. 2022): fine-tunes
of one recipe from the same initial weights under different seeds, whose spread on the real queries is larger
than the effects measured on them (session 19), averaged into one graph of the same size and speed.

    python tools/export/export_aggregator.py --requantize --out models --parity-maps M/03.vlmap M/05.vlmap

re-quantizes the fp32 graph already in ``OUT`` (no checkpoint, no torch model): a new int8 file, its golden
descriptor, ``aggregator_parity.json`` (fp32 vs int8, on the compressed sub-maps of the given maps, or on the
seeded clouds) and the int8 lines of the model card's section (which says which clouds), staged the same way.

Weights (session 13; int8 queries against fp32 descriptors of the same clouds, query windows of 03 / 05 / 08):
QInt8 with ``reduce_range`` (7-bit weights, per tensor; shipped until then) gave cosines >= 0.9987 and a
different first answer than fp32 for 1 / 24 / 21 queries of 27 / 110 / 161; QInt8 per channel >= 0.9993, 1 / 20
/ 23; **QUInt8 per channel >= 0.99987, 0 / 9 / 4**; QUInt8 per tensor 1 / 18 / 26. (Plain QInt8 weights, without
``reduce_range``, saturate the int16 accumulators of AVX2 CPUs without VNNI; QUInt8 weights do not.)
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from aggregator_model import Aggregator, count_parameters, load_checkpoint  # noqa: E402
from export_files import card_span, publish, staged, torch_bytes, write_card_section  # noqa: E402

from voloc.aggregate import Aggregator as OnnxAggregator  # noqa: E402
from voloc.aggregate import aggregator_input, reference_cloud as golden_input  # noqa: E402
from voloc.atomic import write_atomic, write_json  # noqa: E402
from voloc.gpc import file_sha256  # noqa: E402

OPSET = 17
CARD_HEADING = "## Aggregator"
PARITY_FILES = ("map-07", "map-10", "eval/qref-07", "eval/qref-10")   # --cache clouds of the parity check


@contextlib.contextmanager
def _legacy_exporter():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


def export_onnx(model: Aggregator, path: Path) -> Path:
    model.eval()
    xyz, features = golden_input()
    x = torch.from_numpy(aggregator_input(xyz, features))[None]
    with torch.no_grad(), _legacy_exporter():
        torch.onnx.export(model, (x,), str(path), input_names=["points"], output_names=["descriptor"],
                          dynamic_axes={"points": {1: "n"}}, opset_version=OPSET, dynamo=False)
    return path


def activation_matmuls(model_path: Path) -> list[str]:
    """MatMuls with no constant input (attention scores and their weighted sums): kept in float."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    constants = {i.name for i in graph.initializer} | {n.output[0] for n in graph.node if n.op_type == "Constant"}
    return [n.name for n in graph.node if n.op_type == "MatMul" and not any(i in constants for i in n.input)]


QUANTIZATION = "`quantize_dynamic`, QUInt8 weights per output channel, activation-activation matmuls in float"


def quantize(fp32_path: Path, int8_path: Path) -> Path:
    """Dynamic int8 (see QUANTIZATION), written to a temporary file and renamed into place."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    tmp = int8_path.with_name(int8_path.name + ".tmp")
    quantize_dynamic(str(fp32_path), str(tmp), weight_type=QuantType.QUInt8, per_channel=True,
                     nodes_to_exclude=activation_matmuls(fp32_path))
    tmp.replace(int8_path)
    return int8_path


def parity_clouds(cache: Path | None) -> list[np.ndarray]:
    """Seeded clouds (no cache), or up to 6 clouds of each of ``cache``'s PARITY_FILES present; a cache without
    any of them is refused, naming ``--cache``."""
    if cache is None:
        return [np.c_[golden_input(n, seed)] for n, seed in ((300, 1), (1500, 2), (2500, 3))]
    from aggregator_data import CloudSet

    clouds = []
    for name in PARITY_FILES:
        path = cache / f"{name}.npz"
        if path.is_file():
            cs = CloudSet(path)
            clouds += [cs.cloud(i) for i in range(0, len(cs), max(len(cs) // 6, 1))]
    if not clouds:
        raise SystemExit(f"export_aggregator: --cache {cache} holds none of the parity clouds "
                         f"({', '.join(n + '.npz' for n in PARITY_FILES)}; aggregator_data.py writes them) "
                         "or they are empty: pass the aggregator_data.py cache, or leave --cache out for seeded clouds")
    return clouds


def map_clouds(maps, per_map: int = 12) -> list[np.ndarray]:
    """Up to ``per_map`` compressed sub-maps of each map file, evenly spread: real clouds for the parity check."""
    from voloc.mapfile import MapFile

    clouds = []
    for path in maps:
        with MapFile.open(path) as m:
            rows = np.unique(np.linspace(0, len(m.segments) - 1, per_map).round().astype(int))
            clouds += [m.segment_points(int(i)) for i in rows]
    return clouds


def int8_parity(fp32: OnnxAggregator, int8: OnnxAggregator, clouds) -> dict:
    cos = [float(fp32.describe(c[:, :3], c[:, 3:]) @ int8.describe(c[:, :3], c[:, 3:])) for c in clouds]
    return {"clouds": len(clouds), "cosine_fp32_int8_min": min(cos), "cosine_fp32_int8_mean": float(np.mean(cos))}


def golden_record(fp32: OnnxAggregator, int8: OnnxAggregator) -> dict:
    xyz, features = golden_input()
    return {"input": {"function": "voloc.aggregate.reference_cloud", "n": 700, "seed": 1234},
            "aggregator.onnx": {"sha256": fp32.sha256, "descriptor": fp32.describe(xyz, features).tolist()},
            "aggregator.int8.onnx": {"sha256": int8.sha256, "descriptor": int8.describe(xyz, features).tolist()}}


def requantize(out: Path, maps) -> dict:
    """A new int8 file from ``out``'s fp32 graph; its golden descriptor, parity and the card's int8 lines. Made in a
    temporary folder and renamed into ``out`` once all of them are."""
    fp32_path = out / "aggregator.onnx"
    if not fp32_path.is_file():
        raise SystemExit(f"export_aggregator: --requantize needs {fp32_path} (the fp32 graph to quantize)")
    with staged(out) as tmp:
        int8_path = quantize(fp32_path, tmp / "aggregator.int8.onnx")
        fp32, int8 = OnnxAggregator(fp32_path), OnnxAggregator(int8_path)
        clouds = map_clouds(maps) if maps else parity_clouds(None)
        report = dict(int8_parity(fp32, int8, clouds), clouds_from=[Path(m).name for m in maps] or "seeded clouds")
        names = ["aggregator.int8.onnx", "aggregator_golden.json", "aggregator_parity.json"]
        _write(tmp / "aggregator_golden.json", json.dumps(golden_record(fp32, int8), indent=1) + "\n")
        write_json(tmp / "aggregator_parity.json", report)
        card = out / "MODEL_CARD.md"
        text = card.read_text() if card.is_file() else ""
        start, end = card_span(text, CARD_HEADING)
        if start < end:
            clouds_text = "compressed sub-maps" if maps else "seeded clouds (voloc.aggregate.reference_cloud)"
            lines = text[start:end].splitlines()
            for k, line in enumerate(lines):
                if line.startswith("| `aggregator.int8.onnx` |"):
                    lines[k] = f"| `aggregator.int8.onnx` | {int8_path.stat().st_size} | `{file_sha256(int8_path)}` |"
                elif line.startswith("Parameters: ") and "int8 = onnxruntime" in line:
                    lines[k] = line[:line.index("int8 = onnxruntime")] + f"int8 = onnxruntime {QUANTIZATION}."
                elif line.startswith("Parity on ") and ("torch vs int8" in line or "and, re-quantized" in line):
                    cut = line.index("torch vs int8" if "torch vs int8" in line else "and, re-quantized")
                    lines[k] = (line[:cut] + f"and, re-quantized "
                                f"{dt.date.today().isoformat()}, fp32 vs int8 on {report['clouds']} {clouds_text} "
                                f">= {report['cosine_fp32_int8_min']:.5f} (mean "
                                f"{report['cosine_fp32_int8_mean']:.6f}).")
            _write(tmp / "MODEL_CARD.md", text[:start] + "\n".join(lines) + "\n" + text[end:])
            names.append("MODEL_CARD.md")
        publish(tmp, out, names)
    return report


def checkpoint_from_onnx(onnx_path: Path, out: Path, config: dict | None = None) -> Path:
    """A training checkpoint (``train_aggregator.py --init``) holding the weights of an exported fp32 graph, so a
    fine-tune can start from the shipped model when its checkpoint is gone. The graph's initializers are matched
    to the parameters by exporting a copy of the architecture (``config``; default the shipped one) whose every
    parameter is distinct: the exporter names some weights by parameter, others (transposed MatMul weights) by
    number, and both numberings repeat for the same architecture."""
    import tempfile

    import onnx
    from onnx import numpy_helper

    def initializers(path):
        return {i.name: numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer}

    shipped = initializers(onnx_path)
    torch.manual_seed(0)
    model = Aggregator(**(config or {"fourier": 6}))
    with torch.no_grad():
        for p in model.parameters():   # LayerNorm ones and zeros would be shared by the exporter
            p.add_(torch.randn_like(p) * 0.01)
    with tempfile.TemporaryDirectory() as tmp:
        probe = initializers(export_onnx(model, Path(tmp) / "probe.onnx"))
    if set(probe) != set(shipped) or any(probe[k].shape != shipped[k].shape for k in probe):
        raise SystemExit(f"{onnx_path}: its initializers do not match the architecture {model.config}")
    state = {}
    for name, value in model.state_dict().items():
        v = value.numpy()
        match = [(k, a) for k, a in probe.items() if a.size == v.size and (np.array_equal(a.reshape(v.shape), v)
                                                                          or (v.ndim == 2 and np.array_equal(a, v.T)))]
        if len(match) != 1:
            raise SystemExit(f"{onnx_path}: parameter {name} matches {len(match)} initializers")
        k, a = match[0]
        w = shipped[k]
        state[name] = torch.from_numpy((w.reshape(v.shape) if np.array_equal(a.reshape(v.shape), v) else w.T).copy())
    model.load_state_dict(state)
    write_atomic(out, [torch_bytes({"model": model.state_dict(), "step": 0, "config": model.config, "history": [],
                                    "args": {"from_onnx": str(onnx_path)}})])
    return out


def average_checkpoints(paths: list[Path]) -> dict:
    """The uniform weight average of training checkpoints of one architecture: ``{"model", "config", "step",
    "args"}`` with ``step`` the sum and ``args`` the list of each run's arguments. Refuses checkpoints of different
    architectures, or whose parameters differ in names or shapes, naming the file."""
    states = [load_checkpoint(Path(p), "--checkpoint") for p in paths]
    first = states[0]
    for path, st in zip(paths[1:], states[1:]):
        if st["config"] != first["config"]:
            raise SystemExit(f"{path}: architecture {st['config']} is not {paths[0]}'s {first['config']}")
        if {k: v.shape for k, v in st["model"].items()} != {k: v.shape for k, v in first["model"].items()}:
            raise SystemExit(f"{path}: its parameters differ from {paths[0]}'s in names or shapes")
    model = {k: sum(st["model"][k].double() for st in states).div(len(states)).to(v.dtype)
             for k, v in first["model"].items()}
    return {"model": model, "config": first["config"], "step": sum(st["step"] for st in states),
            "args": [st.get("args") for st in states] if len(states) > 1 else first.get("args")}


def _write(path: Path, text: str) -> None:
    """Write through a temporary file and a rename (``write_atomic``): a reader never sees half a file."""
    write_atomic(path, [text.encode()])


def parity(model: Aggregator, fp32: OnnxAggregator, int8: OnnxAggregator, clouds) -> dict:
    cos_fp32, cos_int8 = [], []
    for c in clouds:
        with torch.no_grad():
            t = model(torch.from_numpy(aggregator_input(c[:, :3], c[:, 3:]))[None])[0].numpy()
        cos_fp32.append(float(t @ fp32.describe(c[:, :3], c[:, 3:])))
        cos_int8.append(float(t @ int8.describe(c[:, :3], c[:, 3:])))
    return {"clouds": len(clouds), "cosine_torch_fp32_min": min(cos_fp32), "cosine_torch_int8_min": min(cos_int8),
            "cosine_torch_int8_mean": float(np.mean(cos_int8))}


def card_section(model: Aggregator, state: dict, args, report: dict, fp32_path: Path, int8_path: Path) -> str:
    """The card's ``## Aggregator`` section for the exported files (their names, sizes and hashes)."""
    checkpoint = [str(p) for p in args.checkpoint]
    training = {"checkpoint": checkpoint[0] if len(checkpoint) == 1 else checkpoint, "step": state["step"],
                "args": state["args"]}
    cfg = {"blocks": 2, "latents": 64, "dim": 128, "self_layers": 4, "heads": 4, **state["config"]}
    lines = ["## Aggregator (place descriptor)", "",
             f"Exported {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')} by "
             "`tools/export/export_aggregator.py`. Principal-axis yaw canonicalisation and 180-degree "
             "symmetrisation, "
             + (f"Fourier features of xyz ({cfg['fourier']} octaves), " if cfg.get("fourier") else "")
             + f"T-Net feature transform + {cfg['blocks']} Perceiver blocks ({cfg['latents']} latents x "
             f"{cfg['dim']}, 1 cross + {cfg['self_layers']} self attention layers each, {cfg['heads']} heads) + MLP "
             "head; input (1, N, 6): GPC xyz / box half-size and the 3 GPC features; output a 256-d unit "
             "descriptor.", "",
             "| file | bytes | SHA-256 |", "|---|---|---|"]
    for path in (fp32_path, int8_path):
        lines.append(f"| `{path.name}` | {path.stat().st_size} | `{file_sha256(path)}` |")
    lines += ["", f"Parameters: {count_parameters(model)}. ONNX opset {OPSET}; int8 = onnxruntime {QUANTIZATION}.", "",
              f"Parity on {report['clouds']} clouds: cosine torch vs fp32 >= {report['cosine_torch_fp32_min']:.6f}, "
              f"torch vs int8 >= {report['cosine_torch_int8_min']:.4f} (mean {report['cosine_torch_int8_mean']:.4f}).",
              ""]
    if args.notes:
        lines += [Path(args.notes).read_text().strip() if Path(args.notes).is_file() else args.notes, ""]
    lines += ["Raw training record: `" + json.dumps(training, default=str) + "`", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, nargs="+", help="the training checkpoint (RUNS/<row>/last.pt); "
                    "several: export their uniform weight average (seeds of one recipe)")
    ap.add_argument("--requantize", action="store_true",
                    help="only re-quantize OUT/aggregator.onnx (no checkpoint): int8 file, golden, parity, card")
    ap.add_argument("--parity-maps", type=Path, nargs="*", default=[],
                    help="with --requantize: .vlmap files whose compressed sub-maps are the parity clouds")
    ap.add_argument("--to-checkpoint", type=Path, metavar="ONNX", help="instead: write OUT/from_onnx.pt, a "
                    "training checkpoint with this fp32 graph's weights (train_aggregator.py --init)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, help="aggregator_data.py cache for the parity clouds")
    ap.add_argument("--notes", default="", help="a paragraph for the model card (training summary, results)")
    ap.add_argument("--no-history", action="store_true", help="replace OUT/MODEL_CARD.md's aggregator section "
                    "whole; by default its history is kept and, for a new aggregator.onnx, the old text becomes "
                    "its newest entry (### The previous model ...)")
    args = ap.parse_args(argv)
    if args.requantize:
        print(json.dumps(requantize(args.out, args.parity_maps), indent=2))
        return 0
    if args.to_checkpoint:
        args.out.mkdir(parents=True, exist_ok=True)
        print(checkpoint_from_onnx(args.to_checkpoint, args.out / "from_onnx.pt"))
        return 0
    if args.checkpoint is None:
        ap.error("--checkpoint is required (or --requantize)")
    torch.set_num_threads(1)
    state = average_checkpoints(args.checkpoint)
    if state["config"].get("canonical", True) is False:   # voloc feeds clouds as they are: it would be fed wrongly
        raise SystemExit(f"{args.checkpoint[0]}: a road-frame model (train_aggregator.py --road-frame) takes clouds "
                         "turned into their road frame, which voloc's runtime does not do; not exported")
    model = Aggregator(**state["config"])
    model.load_state_dict(state["model"])
    model.eval()
    clouds = parity_clouds(args.cache)   # a cache without parity clouds: refused before anything is written
    with staged(args.out) as tmp:   # every file made and checked here, then renamed into --out
        fp32_path = export_onnx(model, tmp / "aggregator.onnx")
        int8_path = quantize(fp32_path, tmp / "aggregator.int8.onnx")
        fp32, int8 = OnnxAggregator(fp32_path), OnnxAggregator(int8_path)
        report = parity(model, fp32, int8, clouds)
        golden = golden_record(fp32, int8)
        _write(tmp / "aggregator_golden.json", json.dumps(golden, indent=1) + "\n")
        write_json(tmp / "aggregator_parity.json", report)
        section = card_section(model, state, args, report, fp32_path, int8_path)
        write_card_section(args.out / "MODEL_CARD.md", CARD_HEADING, section, dest=tmp / "MODEL_CARD.md",
                           model_file="aggregator.onnx", history=not args.no_history)
        publish(tmp, args.out, ["aggregator.onnx", "aggregator.int8.onnx", "aggregator_golden.json",
                                "aggregator_parity.json", "MODEL_CARD.md"])
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
