"""Export the aggregator to ONNX, quantize it to int8, check parity and write the golden descriptors.

    python tools/export/export_aggregator.py --checkpoint RUNS/full/last.pt --out models [--cache CACHE]

Writes ``OUT/aggregator.onnx`` (fp32; input ``points`` (1, N, 6) with a dynamic N, output ``descriptor``
(1, 256)), ``OUT/aggregator.int8.onnx`` (onnxruntime ``quantize_dynamic``: QInt8 weights with
``reduce_range=True``, i.e. 7-bit weights, which keeps AVX2 CPUs without VNNI from saturating their int16
accumulators; the attention matmuls between two activations stay float), ``OUT/aggregator_golden.json`` (the
descriptors of both files on a fixed seeded input, pinned by the tests) and the ``## Aggregator`` section of
``OUT/MODEL_CARD.md`` (files, bytes, SHA-256, parameters, training record, parity). With ``--cache``, parity is
measured on real compressed clouds (sub-maps and query clouds of 07 and 10): the cosine between torch, fp32 and
int8 descriptors.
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

from aggregator_model import Aggregator, count_parameters  # noqa: E402

from voloc.aggregate import Aggregator as OnnxAggregator  # noqa: E402
from voloc.aggregate import aggregator_input, reference_cloud as golden_input  # noqa: E402
from voloc.gpc import file_sha256  # noqa: E402

OPSET = 17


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


def quantize(fp32_path: Path, int8_path: Path) -> Path:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(fp32_path), str(int8_path), weight_type=QuantType.QInt8, reduce_range=True,
                     nodes_to_exclude=activation_matmuls(fp32_path))
    return int8_path


def parity_clouds(cache: Path | None) -> list[np.ndarray]:
    if cache is None:
        return [np.c_[golden_input(n, seed)] for n, seed in ((300, 1), (1500, 2), (2500, 3))]
    from aggregator_data import CloudSet

    clouds = []
    for name in ("map-07", "map-10", "eval/qref-07", "eval/qref-10"):
        path = cache / f"{name}.npz"
        if path.is_file():
            cs = CloudSet(path)
            clouds += [cs.cloud(i) for i in range(0, len(cs), max(len(cs) // 6, 1))]
    return clouds


def parity(model: Aggregator, fp32: OnnxAggregator, int8: OnnxAggregator, clouds) -> dict:
    cos_fp32, cos_int8 = [], []
    for c in clouds:
        with torch.no_grad():
            t = model(torch.from_numpy(aggregator_input(c[:, :3], c[:, 3:]))[None])[0].numpy()
        cos_fp32.append(float(t @ fp32.describe(c[:, :3], c[:, 3:])))
        cos_int8.append(float(t @ int8.describe(c[:, :3], c[:, 3:])))
    return {"clouds": len(clouds), "cosine_torch_fp32_min": min(cos_fp32), "cosine_torch_int8_min": min(cos_int8),
            "cosine_torch_int8_mean": float(np.mean(cos_int8))}


def write_card_section(card: Path, section: str) -> None:
    """Replace (or append) the ``## Aggregator`` section of the model card, keeping the other sections."""
    text = card.read_text() if card.is_file() else "# voloc models\n"
    start = text.find("## Aggregator")
    if start >= 0:
        end = text.find("\n## ", start + 1)
        text = text[:start] + text[end + 1:] if end >= 0 else text[:start]
    card.write_text(text.rstrip("\n") + "\n\n" + section)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--cache", type=Path, help="aggregator_data.py cache for the parity clouds")
    ap.add_argument("--notes", default="", help="a paragraph for the model card (training summary, results)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    state = torch.load(args.checkpoint, weights_only=False, map_location="cpu")
    model = Aggregator(**state["config"])
    model.load_state_dict(state["model"])
    model.eval()
    fp32_path = export_onnx(model, args.out / "aggregator.onnx")
    int8_path = quantize(fp32_path, args.out / "aggregator.int8.onnx")
    fp32, int8 = OnnxAggregator(fp32_path), OnnxAggregator(int8_path)
    report = parity(model, fp32, int8, parity_clouds(args.cache))
    xyz, features = golden_input()
    golden = {"input": {"function": "voloc.aggregate.reference_cloud", "n": 700, "seed": 1234},
              "aggregator.onnx": {"sha256": fp32.sha256, "descriptor": fp32.describe(xyz, features).tolist()},
              "aggregator.int8.onnx": {"sha256": int8.sha256, "descriptor": int8.describe(xyz, features).tolist()}}
    (args.out / "aggregator_golden.json").write_text(json.dumps(golden, indent=1) + "\n")
    (args.out / "aggregator_parity.json").write_text(json.dumps(report, indent=2) + "\n")
    training = {"checkpoint": str(args.checkpoint), "step": state["step"], "args": state["args"]}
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
    lines += ["", f"Parameters: {count_parameters(model)}. ONNX opset {OPSET}; int8 = onnxruntime "
              "`quantize_dynamic`, QInt8 weights, `reduce_range=True`, activation-activation matmuls in float.", "",
              f"Parity on {report['clouds']} clouds: cosine torch vs fp32 >= {report['cosine_torch_fp32_min']:.6f}, "
              f"torch vs int8 >= {report['cosine_torch_int8_min']:.4f} (mean {report['cosine_torch_int8_mean']:.4f}).",
              ""]
    if args.notes:
        lines += [Path(args.notes).read_text().strip() if Path(args.notes).is_file() else args.notes, ""]
    lines += ["Raw training record: `" + json.dumps(training, default=str) + "`", ""]
    write_card_section(args.out / "MODEL_CARD.md", "\n".join(lines))
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
