"""Export the GPC autoencoder to ONNX, quantize the encoder to int8 and check parity.

    python tools/export/export_gpc.py --checkpoint RUN/last.pt --out DIR [--parity SEQ_DIR | FILE.npy ...]
        [--max-range 50]
    python tools/export/export_gpc.py --random-init --out DIR          # pipeline check without training

Writes ``DIR/gpc_encoder.onnx`` (fp32), ``DIR/gpc_encoder.int8.onnx`` (onnxruntime ``quantize_dynamic``: int8
weights with ``reduce_range=True``, i.e. 7-bit, which avoids the int16 accumulation overflow of AVX2 without
VNNI; activations quantized per call; the matmuls on coordinates stay float, see ``float_only_matmuls``),
``DIR/gpc_decoder.onnx`` (fp32), ``DIR/parity.json`` and ``DIR/MODEL_CARD.md`` (its ``## GPC`` section: files,
bytes, SHA-256, parameters, training, parity; the card's other sections and this one's history are kept, the
replaced text of another encoder becoming its newest history entry; ``--no-history`` drops both). Everything is
made and checked in a temporary folder beside ``DIR`` and renamed into ``DIR`` only once the parity check has run,
so a failed export leaves ``DIR`` as it was.

Parity, on each parity cloud (sub-maps of the given sequences, or .npy (N, 3) clouds): max and mean absolute
difference of the encoder features, torch vs ONNX fp32 vs ONNX int8; chamfer (metres) of the decoded cloud to
the input for torch, ONNX fp32, ONNX int8, and ONNX int8 after a round trip through the map file's quantization
(uint16 xyz, uint8 features); and the encoder's run time (pyramid + ONNX, one thread). Sequence folders are cut
into sub-maps with LiDAR points within ``--max-range`` (default 50 m) of their scanner: the range the shipped GPC
was trained and its card's parity measured at (``voloc build-map`` cuts at 80 m since 2026-12-17).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from export_files import check_options, publish, staged, write_card_section  # noqa: E402
from gpc_model import (DECODER_INPUTS, ENCODER_INPUTS, GPCAutoencoder, count_parameters,  # noqa: E402
                       pyramid_tensors)

from voloc import gpc  # noqa: E402
from voloc.atomic import write_json  # noqa: E402

LEVEL_AXES = {"points0": "n0", "points1": "n1", "points2": "n2", "parents0": "n0", "ends01": "n1",
              "neighbors1": "n1", "pool12": "n2", "neighbors2": "n2"}
OPSET = 17
CARD_HEADING = "## GPC"
PARITY_MAX_RANGE = 50.0   # m: the sub-maps of the shipped GPC's training and of its card's parity figures


def example_cloud(seed: int = 0, n: int = 6000) -> np.ndarray:
    """A small synthetic scene (ground, a wall, a pole) that exercises every level of the pyramid."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-8, 8, (n, 2)), rng.normal(-1.7, 0.02, n)]
    wall = np.c_[rng.uniform(-8, 8, n // 2), np.full(n // 2, 5.0) + rng.normal(0, 0.02, n // 2),
                 rng.uniform(-1.7, 2.0, n // 2)]
    pole = np.c_[rng.normal(2, 0.05, n // 4), rng.normal(-3, 0.05, n // 4), rng.uniform(-1.7, 3.0, n // 4)]
    return np.concatenate([ground, wall, pole]).astype(np.float32)


@contextlib.contextmanager
def _legacy_exporter():
    """The TorchScript exporter (``dynamo=False``) is deprecated but needs no onnxscript and handles the dynamic
    point counts as plain ``dynamic_axes``; silence its deprecation notices."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        yield


def export_encoder(encoder: torch.nn.Module, path: Path, cloud: np.ndarray | None = None) -> Path:
    encoder.eval()
    feeds = pyramid_tensors(gpc.build_pyramid(example_cloud() if cloud is None else cloud))
    axes = {name: {0: LEVEL_AXES[name]} for name in ENCODER_INPUTS}
    axes["features"] = {0: "n2"}
    with torch.no_grad(), _legacy_exporter():
        torch.onnx.export(encoder, tuple(feeds[k] for k in ENCODER_INPUTS), str(path),
                          input_names=list(ENCODER_INPUTS), output_names=["features"], dynamic_axes=axes,
                          opset_version=OPSET, dynamo=False)
    return path


def export_decoder(decoder: torch.nn.Module, path: Path, n_features: int = 3) -> Path:
    decoder.eval()
    pyramid = gpc.build_pyramid(example_cloud())
    xyz = torch.from_numpy(pyramid.points[2])
    features = torch.zeros((len(xyz), n_features))
    neighbors = torch.from_numpy(gpc.decoder_neighbors(pyramid.points[2]))
    axes = {"xyz": {0: "nc"}, "features": {0: "nc"}, "neighbors": {0: "nc"}, "points": {0: "n_out"},
            "points_coarse": {0: "n_coarse"}}
    with torch.no_grad(), _legacy_exporter():
        torch.onnx.export(decoder, (xyz, features, neighbors), str(path), input_names=list(DECODER_INPUTS),
                          output_names=["points", "points_coarse"], dynamic_axes=axes, opset_version=OPSET,
                          dynamo=False)
    return path


def float_only_matmuls(model_path: Path) -> list[str]:
    """MatMuls whose inputs are coordinates (kernel-point distances, ``linear_p`` and its mask corrections):
    large values that cancel, which 8-bit activations would wreck; they stay in float."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    return [n.name for n in graph.node if n.op_type == "MatMul"
            and ("linear_p" in n.name or n.name.endswith("/conv0/MatMul") or "/conv/MatMul" in n.name)]


def quantize_encoder(fp32_path: Path, int8_path: Path) -> Path:
    """Dynamic int8 (QInt8 weights, reduce_range=True) of the feature matmuls; coordinate matmuls stay float."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(fp32_path), str(int8_path), weight_type=QuantType.QInt8, reduce_range=True,
                     nodes_to_exclude=float_only_matmuls(fp32_path))
    return int8_path


def map_roundtrip(xyz: np.ndarray, features: np.ndarray) -> np.ndarray:
    """xyz + features through ``write_map`` / ``MapFile`` (uint16 xyz, uint8 features), as a map stores them."""
    from voloc.mapfile import MapFile, Segment, write_map

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "roundtrip.vlmap"
        write_map(path, [Segment(0, "parity", 0, (0.0, 0.0, 0.0))], [np.c_[xyz, features]], map_id="parity",
                  created="2000-01-01T00:00:00+00:00")
        with MapFile.open(path) as m:
            return m.segment_points(0)


def parity(model: GPCAutoencoder, encoder_fp32: Path, encoder_int8: Path, decoder_path: Path,
           clouds: list[np.ndarray]) -> dict:
    """Parity figures (module docstring) per cloud and their worst/mean over the clouds."""
    enc32 = gpc.GPCEncoder(encoder_fp32)
    enc8 = gpc.GPCEncoder(encoder_int8)
    dec = gpc.GPCDecoder(decoder_path)
    model.eval()
    rows = []
    for cloud in clouds:
        pyramid = gpc.build_pyramid(cloud)
        target = pyramid.points[0]
        with torch.no_grad():
            feeds = pyramid_tensors(pyramid)
            f_torch = model.encoder(*(feeds[k] for k in ENCODER_INPUTS))
            fine_torch, _ = model.decoder(feeds["points2"], f_torch, feeds["neighbors2"])
        f_torch = f_torch.numpy()
        xyz, f32 = enc32.encode_pyramid(pyramid)
        _, f8 = enc8.encode_pyramid(pyramid)
        stored = map_roundtrip(xyz, f8)
        t_enc = []
        for _ in range(5):
            t0 = time.perf_counter()
            enc8.encode(cloud)
            t_enc.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        decoded8 = dec.decode(xyz, f8)
        t_dec = time.perf_counter() - t0
        rows.append({
            "points": int(len(cloud)), "points_0.1m": int(len(target)), "compressed": int(len(xyz)),
            "feat_maxabs_torch_vs_fp32": float(np.abs(f_torch - f32).max()),
            "feat_maxabs_torch_vs_int8": float(np.abs(f_torch - f8).max()),
            "feat_meanabs_torch_vs_int8": float(np.abs(f_torch - f8).mean()),
            "chamfer_torch_m": gpc.chamfer_distance(fine_torch.numpy(), target),
            "chamfer_fp32_m": gpc.chamfer_distance(dec.decode(xyz, f32), target),
            "chamfer_int8_m": gpc.chamfer_distance(decoded8, target),
            "chamfer_int8_mapfile_m": gpc.chamfer_distance(dec.decode(stored[:, :3], stored[:, 3:]), target),
            "encode_int8_ms_min": 1e3 * min(t_enc), "decode_ms": 1e3 * t_dec,
        })
    summary = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        summary[key] = max(values) if key.startswith("feat_max") else float(np.mean(values))
    return {"per_cloud": rows, "summary": summary}


def parity_clouds(sources: list[str], limit: int = 4, max_range: float = PARITY_MAX_RANGE) -> list[np.ndarray]:
    """The first ``limit`` parity clouds: .npy (N, 3+) files as they are, sequence folders cut into sub-maps
    (``voloc.mapbuild.submaps``, LiDAR points within ``max_range`` m); a seeded synthetic scene without sources.
    Sources that give no cloud are refused, naming ``--parity``."""
    clouds = []
    for source in sources:
        path = Path(source)
        if path.suffix == ".npy":
            clouds.append(np.load(path).astype(np.float32)[:, :3])
        elif (path / "DONE").is_file():   # a make_submaps.py folder, as train_gpc.py takes it: used as it was cut
            clouds += [np.load(f)["points"].astype(np.float32)[:, :3] for f in sorted(path.glob("*.npz"))[:limit]]
        else:
            from voloc.kitti import load_sequence
            from voloc.mapbuild import SubmapConfig, submaps

            clouds += [points for _, points in submaps(load_sequence(path), SubmapConfig(max_range=max_range))]
    if sources and not clouds:
        raise SystemExit(f"export_gpc: --parity {' '.join(map(str, sources))} gave no cloud (sequence folders "
                         "with LiDAR scans, make_submaps.py folders, or .npy (N, 3) files)")
    if not clouds:
        clouds = [example_cloud(1, 20000)]
    return clouds[:limit]


def clouds_from(sources: list[str], max_range: float) -> str:
    """What the parity clouds were, for the card: the .npy files, or the sequences' sub-maps and their range."""
    if not sources:
        return "a seeded synthetic scene"
    from train_gpc import folder_done

    seqs, folders, files = [], [], []
    for source in map(Path, sources):
        if source.suffix == ".npy":
            files.append(source.name)
        elif (source / "DONE").is_file():   # a make_submaps.py folder: the range its DONE says it was cut at
            cut = ((folder_done(source) or {}).get("config") or {}).get("max_range")
            folders.append(f"make_submaps.py sub-maps of {source.name}" + (f" (cut at {cut:g} m)" if cut else ""))
        else:
            seqs.append(source.name)
    return ", ".join(([f"sub-maps of {' '.join(seqs)} cut at {max_range:g} m"] if seqs else []) + folders + files)


def model_card(files: dict[str, Path], model: GPCAutoencoder, training: dict, report: dict) -> str:
    """The card's ``## GPC`` section for the exported ``files`` (their names, sizes and hashes)."""
    s = report["summary"]
    lines = [
        "## GPC (Geometry-Preserving Compressor)",
        "",
        f"Exported {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')} by "
        "`tools/export/export_gpc.py`. Encoder: rigid-KPConv blocks on the 0.1 / 0.5 / 1.0 m grid pyramid of "
        "`voloc.gpc.build_pyramid`; output 3 features in (-1, 1) per occupied 1.0 m cell (its barycentre is the "
        "compressed point's xyz). Decoder: 128 points per compressed point (8 x 16 children).",
        "",
        "| file | bytes | SHA-256 |",
        "|---|---|---|",
    ]
    for name, path in files.items():
        lines.append(f"| `{path.name}` | {path.stat().st_size} | `{gpc.file_sha256(path)}` |")
    lines += [
        "",
        f"Parameters: encoder {count_parameters(model.encoder)}, decoder {count_parameters(model.decoder)}. "
        f"ONNX opset {OPSET}; int8 = onnxruntime `quantize_dynamic`, QInt8 weights, `reduce_range=True`.",
        "",
        "Training: " + (json.dumps(training, sort_keys=True, default=str) if training else "none (random init)"),
        "",
        f"Parity over {len(report['per_cloud'])} clouds ({report['clouds_from']}; mean; feature differences: max):",
        "",
        "| figure | value |",
        "|---|---|",
    ]
    for key, value in s.items():
        lines.append(f"| {key} | {value:.6g} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a train_gpc.py checkpoint (last.pt)")
    source.add_argument("--random-init", action="store_true", help="export an untrained model (pipeline check)")
    ap.add_argument("--out", type=Path, required=True, help="output folder for the ONNX files and the card")
    ap.add_argument("--parity", nargs="*", default=[], help="sequence folders or .npy clouds for the parity check")
    ap.add_argument("--max-range", type=float, default=PARITY_MAX_RANGE, metavar="M",
                    help=f"cut the --parity sequences with LiDAR points within M of their scanner (default "
                         f"{PARITY_MAX_RANGE:g}: the shipped GPC's training and card)")
    ap.add_argument("--no-history", action="store_true", help="replace the card's GPC section whole; by default "
                    "its history is kept and, for a new gpc_encoder.onnx, the old text becomes its newest entry")
    args = ap.parse_args(argv)
    check_options(ap, args, {"max_range": (False, 0, False)})
    torch.set_num_threads(1)

    training: dict = {}
    if args.checkpoint:
        from train_gpc import build_model, load_checkpoint

        state = load_checkpoint(args.checkpoint, "--checkpoint")
        model = build_model(state["model_config"])
        model.load_state_dict(state["model"])
        training = {"checkpoint": str(args.checkpoint), "step": state["step"],
                    "minutes": round(state["elapsed"] / 60, 2), "data": state["config"].get("data"),
                    "command": " ".join(map(str, state["config"].get("argv") or [])),
                    "val": state.get("val")}
    else:
        torch.manual_seed(0)
        model = GPCAutoencoder()
    model.eval()
    clouds = parity_clouds(args.parity, max_range=args.max_range)   # bad --parity: refused before any export

    with staged(args.out) as tmp:   # every file made and checked here, then renamed into --out
        files = {"encoder": tmp / "gpc_encoder.onnx", "encoder_int8": tmp / "gpc_encoder.int8.onnx",
                 "decoder": tmp / "gpc_decoder.onnx"}
        export_encoder(model.encoder, files["encoder"])
        quantize_encoder(files["encoder"], files["encoder_int8"])
        export_decoder(model.decoder, files["decoder"])
        report = parity(model, files["encoder"], files["encoder_int8"], files["decoder"], clouds)
        report["clouds_from"] = clouds_from(args.parity, args.max_range)
        section = model_card(files, model, training, report)
        write_json(tmp / "parity.json", report)
        write_card_section(args.out / "MODEL_CARD.md", CARD_HEADING, section, append=False,
                           dest=tmp / "MODEL_CARD.md", model_file="gpc_encoder.onnx", history=not args.no_history)
        publish(tmp, args.out, [p.name for p in files.values()] + ["parity.json", "MODEL_CARD.md"])
    print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
