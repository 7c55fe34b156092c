"""Train the GPC autoencoder (``gpc_model.py``) self-supervised on sub-maps of KITTI-layout sequences.

    python tools/export/train_gpc.py --data SEQ_DIR [SEQ_DIR ...] --out RUN_DIR [--val SEQ_DIR ... [--watch-val]]
        [--cache CACHE_DIR] [--minutes M | --steps N] [--resume] [--crop 16] [--variants 16] [--threads 1]

Data. Every sequence is cut into sub-maps by ``voloc.mapbuild.submaps`` (the same code as ``voloc build-map``)
and each sub-map is cached as ``CACHE/submaps/<seq>-<hash>/<id>.npz``. A training sample is sub-map i in
variant v: a random yaw about the box centre and a random ``crop`` x ``crop`` m window (full height) inside the
box, both drawn from a seed fixed by (i, v); its grid pyramid is built by ``voloc.gpc.build_pyramid`` (the SDK's
function, so training sees exactly what the device computes) and cached as
``CACHE/pyramids-f<PYRAMID_FORMAT>/<seq>-<id>-<key>-v<v>-c<crop>.npz`` (``key``: a hash of the sub-map file's
resolved path, size and modification time, so two folders of the same name never share a pyramid).
``--variants`` sets how many distinct augmentations a sub-map gets; the cache grows with it (~1.3 MB per 16 m
crop), so for large runs pass ``--no-pyramid-cache`` (the pyramid of a crop takes 10-20 ms, a training step
~250 ms; nothing is cached then, the validation's pyramids neither).

Loss: symmetric chamfer (mean point distance, metres, not squared) between the decoded points and the 0.1 m
points, plus ``--coarse-weight`` times the same between the first upsampling and the 0.5 m barycentres. Nearest
neighbours come from scipy's cKDTree on detached copies; distances are differentiated through the pairs.
Quantization noise on the features (``--feature-levels``) and on the decoder's xyz (``--xyz-step``) makes the
decoder robust to what the map file stores.

Output: ``RUN/config.json``, ``RUN/log.jsonl`` (one line per logged step and per validation),
``RUN/last.pt`` (model, optimizer, step, elapsed time, the sample generator's and torch's random states;
``--resume`` continues from it, and N steps then ``--resume --steps M`` give the weights of M steps in one run,
bit for bit on one CPU thread; ``--reseed-on-resume`` reseeds instead, as the shipped GPC's resumed phase did)
and ``RUN/best.pt`` (best validation chamfer). A ``RUN/last.pt`` without ``--resume`` is refused: a new run
would overwrite it. Single-threaded by default: the machines are shared.

The test twins 07 and 10 are refused in ``--data``, and in ``--val`` unless ``--watch-val`` says the validation
is only watched (logged, no ``best.pt``): what the shipped GPC did, which exported ``last.pt``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))

from export_files import TEST_SEQUENCES, check_options, torch_bytes  # noqa: E402
from gpc_model import GPCAutoencoder, GPCDecoder, GPCEncoder, count_parameters  # noqa: E402

from voloc.atomic import write_atomic, write_json  # noqa: E402
from voloc.gpc import ENCODER_INPUTS, PYRAMID_FORMAT, Pyramid, build_pyramid  # noqa: E402
from voloc.kitti import load_sequence  # noqa: E402
from voloc.mapbuild import SubmapConfig, submaps  # noqa: E402

log = logging.getLogger("train_gpc")

PYRAMID_KEYS = ENCODER_INPUTS  # what a cached pyramid holds: exactly the encoder's inputs


# --------------------------------------------------------------------------------------------------- data


def cache_submaps(seq_dir: Path, cache: Path, config: SubmapConfig) -> list[Path]:
    """Cut a sequence into sub-maps once; returns the cached files (one per sub-map). A folder written by
    ``make_submaps.py`` (sub-maps of a rendered twin, with a DONE marker) is used as it is."""
    if (seq_dir / "DONE").is_file():
        return sorted(seq_dir.glob("*.npz"))
    tag = hashlib.sha256(json.dumps([str(seq_dir.resolve()), config.to_dict()], sort_keys=True).encode())
    folder = cache / "submaps" / f"{seq_dir.name}-{tag.hexdigest()[:10]}"
    done = folder / "DONE"
    if not done.exists():
        folder.mkdir(parents=True, exist_ok=True)
        seq = load_sequence(seq_dir)
        t0 = time.time()
        n = 0
        for segment, points in submaps(seq, config):
            np.savez(folder / f"{segment.id:05d}.npz", points=points, center=np.array(segment.center),
                     frame=segment.frame, sequence=segment.sequence)
            n += 1
        write_atomic(done, [json.dumps({"submaps": n, "seconds": time.time() - t0}).encode()])
        log.info("cut %s into %d sub-maps in %.1f s", seq_dir, n, time.time() - t0)
    return sorted(folder.glob("*.npz"))


def folder_done(folder: Path) -> dict | None:
    """The DONE record of a ``make_submaps.py`` folder (None for a raw sequence, or a DONE that is not JSON)."""
    try:
        done = json.loads((folder / "DONE").read_text())
    except (OSError, ValueError):
        return None
    return done if isinstance(done, dict) else None


def sequence_of(folder: Path) -> str:
    """The KITTI sequence a --data / --val folder holds: its DONE's ``sequence``, else the folder's name."""
    done = folder_done(folder) or {}
    return str(done.get("sequence") or folder.resolve().name)


def cut_configs(folders: list[Path], config: SubmapConfig) -> dict | None:
    """How the sub-maps of ``folders`` were cut, for config.json: a ``make_submaps.py`` folder's DONE ``config``
    (None where it records none), ``config`` for a raw sequence; one dict when all agree, else one per folder."""
    cut = {str(f): ((folder_done(f) or {}).get("config") if (f / "DONE").is_file() else config.to_dict())
           for f in folders}
    values = list(cut.values())
    return values[0] if values and all(v == values[0] for v in values) else cut


def augment(points: np.ndarray, seed: int, crop: float, box: float = 40.0) -> np.ndarray:
    """Random yaw about the box centre, then a random crop x crop m window (full height) inside the box."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    rotated = points @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32).T
    if crop <= 0 or crop >= box:
        return rotated
    # the window must stay inside the rotated box's inscribed square to avoid empty corners
    reach = max(box / 2 / max(abs(c) + abs(s), 1.0) - crop / 2, 0.0)
    centre = rng.uniform(-reach, reach, size=2)
    keep = np.all(np.abs(rotated[:, :2] - centre) < crop / 2, axis=1)
    out = rotated[keep]
    out[:, :2] -= centre.astype(np.float32)
    return out


def pyramid_arrays(pyramid: Pyramid) -> dict[str, np.ndarray]:
    return pyramid.feeds()


def pyramid_key(submap_file: Path) -> str:
    """A sub-map file's cache key: a hash of its resolved path, size and modification time (two folders with the same
    name, or a folder cut again, never share a cached pyramid)."""
    st = submap_file.stat()
    ident = f"{submap_file.resolve()}|{st.st_size}|{st.st_mtime_ns}"
    return hashlib.sha256(ident.encode()).hexdigest()[:12]


def load_sample(submap_file: Path, variant: int, crop: float, cache: Path | None,
                key: str | None = None) -> dict[str, np.ndarray] | None:
    """The pyramid of (sub-map, variant), cached under ``cache`` (None: built every time, nothing written); None
    when the crop is nearly empty. ``key``: the file's ``pyramid_key`` when the caller holds it (else computed)."""
    if cache is not None and key is None:
        key = pyramid_key(submap_file)
    target = None if cache is None else (cache / f"pyramids-f{PYRAMID_FORMAT}" / f"{submap_file.parent.name}-"
                                         f"{submap_file.stem}-{key}-v{variant}-c{crop:g}.npz")
    if target is not None and target.exists():
        with np.load(target) as z:
            return {k: z[k] for k in PYRAMID_KEYS}
    points = np.load(submap_file)["points"]
    seed = int.from_bytes(hashlib.sha256(f"{submap_file.parent.name}/{submap_file.stem}/{variant}".encode())
                          .digest()[:8], "little")
    cloud = augment(points, seed, crop) if variant > 0 else points
    if len(cloud) < 200:
        return None
    arrays = pyramid_arrays(build_pyramid(cloud))
    if target is None:
        return arrays
    target.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(target, [buf.getvalue()])
    return arrays


def to_tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}


# --------------------------------------------------------------------------------------------------- loss


def chamfer(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Symmetric chamfer (metres, not squared): (mean_p min_t |p - t| + mean_t min_p |p - t|) / 2."""
    p = pred.detach().numpy().astype(np.float64)
    t = target.detach().numpy().astype(np.float64)
    _, i_pt = cKDTree(t).query(p, k=1, workers=1)
    _, i_tp = cKDTree(p).query(t, k=1, workers=1)
    i_pt = torch.from_numpy(i_pt.astype(np.int64))
    i_tp = torch.from_numpy(i_tp.astype(np.int64))
    d_pt = torch.sqrt(((pred - target[i_pt]) ** 2).sum(1) + 1e-12)
    d_tp = torch.sqrt(((target - pred[i_tp]) ** 2).sum(1) + 1e-12)
    return (d_pt.mean() + d_tp.mean()) / 2


# --------------------------------------------------------------------------------------------------- loop


def build_model(config: dict) -> GPCAutoencoder:
    encoder = GPCEncoder(widths=tuple(config["widths"]), n_features=config["features"])
    decoder = GPCDecoder(n_features=config["features"], width=config["decoder_width"],
                         children=tuple(config["children"]))
    return GPCAutoencoder(encoder, decoder)


def load_checkpoint(path: Path, what: str) -> dict:
    """A train_gpc.py checkpoint, or SystemExit naming ``what`` and the file (``export_files.read_checkpoint``)."""
    from export_files import read_checkpoint

    return read_checkpoint(path, what, "train_gpc.py", ("model", "model_config", "step"))


@torch.no_grad()
def validate(model: GPCAutoencoder, files: list[Path], cache: Path | None) -> dict:
    """Chamfer of the whole sub-maps ``files`` (pyramids cached under ``cache``; None: none written)."""
    model.eval()
    fine, coarse, ratio = [], [], []
    for f in files:
        arrays = load_sample(f, 0, 0, cache)
        if arrays is None:
            continue
        feeds = to_tensors(arrays)
        _, out_fine, out_coarse = model(feeds)
        fine.append(float(chamfer(out_fine, feeds["points0"])))
        coarse.append(float(chamfer(out_coarse, feeds["points1"])))
        ratio.append(len(arrays["points0"]) / len(arrays["points2"]))
    model.train()
    return {"val_chamfer_m": float(np.mean(fine)), "val_chamfer_coarse_m": float(np.mean(coarse)),
            "val_points_per_compressed": float(np.mean(ratio)), "val_submaps": len(fine)}


def refuse_test_sequences(data: list[Path], val: list[Path], watch_val: bool) -> None:
    """The test twins (TEST_SEQUENCES) are never trained on, and validated on only when ``--watch-val`` says the
    validation chooses nothing (no best.pt)."""
    for flag, folders in (("--data", data), ("--val", val)):
        test = [str(f) for f in folders if sequence_of(f) in TEST_SEQUENCES]
        if test and flag == "--data":
            raise SystemExit(f"--data {' '.join(test)}: the test sequences {' / '.join(TEST_SEQUENCES)} are never "
                             "trained on")
        if test and not watch_val:
            raise SystemExit(f"--val {' '.join(test)}: a test sequence ({' / '.join(TEST_SEQUENCES)}) must not choose "
                             "the checkpoint (best.pt): add --watch-val to only watch it (and export last.pt), or "
                             "validate on another twin")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", type=Path, required=True,
                    help="KITTI-layout sequence folders (or make_submaps.py output folders) to train on; not 07 / 10")
    ap.add_argument("--val", nargs="*", type=Path, default=[], help="sequence folders to validate on (full sub-maps); "
                    "the best validation chamfer is kept as best.pt")
    ap.add_argument("--watch-val", action="store_true", help="the --val sequences are only watched: logged, no "
                    "best.pt (needed for the test twins 07 / 10, which must choose nothing; export last.pt)")
    ap.add_argument("--out", type=Path, required=True, help="run folder (config, log, checkpoints)")
    ap.add_argument("--cache", type=Path, default=None, help="cache folder (default: RUN/../gpc_cache)")
    ap.add_argument("--resume", action="store_true", help="continue from RUN/last.pt, exactly where it stopped")
    ap.add_argument("--reseed-on-resume", action="store_true", help="with --resume: draw the samples from seed + "
                    "step and the noise from seed, as train_gpc.py resumed before 2026-12-18 (the shipped GPC's "
                    "second phase), instead of going on with last.pt's random states")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this much training time")
    ap.add_argument("--steps", type=int, default=None, help="stop after this many steps (total, with --resume)")
    ap.add_argument("--crop", type=float, default=16.0, help="training window (m, square; 0 = whole sub-map)")
    ap.add_argument("--variants", type=int, default=16, help="augmented variants per sub-map")
    ap.add_argument("--no-pyramid-cache", action="store_true",
                    help="build every sample's pyramid on the fly (10-20 ms) instead of caching it (~1.3 MB each)")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--lr-half-life", type=float, default=20000, help="steps over which the learning rate halves")
    ap.add_argument("--coarse-weight", type=float, default=0.5)
    ap.add_argument("--feature-levels", type=int, default=256, help="quantization noise for the features (0: off)")
    ap.add_argument("--xyz-step", type=float, default=0.0, help="quantization noise for the decoder's xyz (m)")
    ap.add_argument("--widths", type=int, nargs=3, default=[16, 32, 32])
    ap.add_argument("--decoder-width", type=int, default=32)
    ap.add_argument("--children", type=int, nargs=2, default=[8, 16])
    ap.add_argument("--log-every", type=int, default=20)
    ap.add_argument("--val-every", type=int, default=500)
    ap.add_argument("--save-every", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-range", type=float, default=50.0, metavar="M",
                    help="cut raw sequences with LiDAR points within M of their scanner (default 50, as the shipped "
                         "GPC was trained; make_submaps.py folders are used as they were cut, see their DONE)")
    args = ap.parse_args(argv)
    count, positive, non_negative = (True, 1, True), (False, 0, False), (False, 0, True)
    check_options(ap, args, {**dict.fromkeys(("steps", "variants", "save_every", "log_every", "val_every", "threads",
                                              "widths", "decoder_width", "children"), count),
                             **dict.fromkeys(("minutes", "lr", "lr_half_life", "max_range"), positive),
                             **dict.fromkeys(("crop", "coarse_weight", "xyz_step"), non_negative),
                             "feature_levels": (True, 0, True)})
    if (args.out / "last.pt").is_file() and not args.resume:   # a new run would overwrite it at its first save
        raise SystemExit(f"{args.out / 'last.pt'} exists: add --resume to go on from it, or choose another --out")
    for flag, folder in (("--out", args.out), ("--cache", args.cache)):
        if folder is not None and folder.exists() and not folder.is_dir():
            raise SystemExit(f"{flag} {folder}: not a folder")
    refuse_test_sequences(args.data, args.val, args.watch_val)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cache: Path = args.cache or out.parent / "gpc_cache"
    model_config = {"widths": args.widths, "features": 3, "decoder_width": args.decoder_width,
                    "children": args.children}
    submap_config = SubmapConfig(max_range=args.max_range)
    config = {"argv": sys.argv if argv is None else argv, "model": model_config,
              "data": [str(p) for p in args.data], "val": [str(p) for p in args.val],
              "submap_config": cut_configs(args.data, submap_config),
              **({"val_submap_config": cut_configs(args.val, submap_config)} if args.val else {}),
              **{k: v for k, v in vars(args).items() if k not in ("data", "val", "out", "cache")}}
    write_json(out / "config.json", config, default=str)

    train_files = [f for seq in args.data for f in cache_submaps(seq, cache, submap_config)]
    val_files = [f for seq in args.val for f in cache_submaps(seq, cache, submap_config)]
    if not train_files:
        raise SystemExit("no training sub-maps")
    log.info("%d training sub-maps, %d validation sub-maps", len(train_files), len(val_files))

    model = build_model(model_config)
    log.info("parameters: encoder %d, decoder %d", count_parameters(model.encoder), count_parameters(model.decoder))
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    step, elapsed, best = 0, 0.0, math.inf
    rng = np.random.default_rng(args.seed)   # the sample order; torch's generator draws the quantization noise
    if args.resume and (out / "last.pt").exists():
        state = load_checkpoint(out / "last.pt", "--resume:")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, elapsed, best = state["step"], state["elapsed"], state.get("best", math.inf)
        if "rng" in state and "torch_rng" in state and not args.reseed_on_resume:   # both go on where they stopped
            rng.bit_generator.state = state["rng"]
            torch.set_rng_state(state["torch_rng"])
        else:   # torch's generator stays as seeded above
            if not args.reseed_on_resume:
                log.warning("%s holds no random states (written before they were saved): resuming with the samples "
                            "drawn from seed + step, which an uninterrupted run would not have drawn", out / "last.pt")
            rng = np.random.default_rng(args.seed + step)
        log.info("resumed at step %d (%.1f min trained)", step, elapsed / 60)
    elif args.resume:
        log.info("--resume: no %s yet, so the run starts at step 0", out / "last.pt")

    def save(name: str, extra: dict | None = None) -> None:
        state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                 "elapsed": elapsed, "best": best, "model_config": model_config, "config": config,
                 "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), **(extra or {})}
        write_atomic(out / name, [torch_bytes(state)])

    pyramid_cache = None if args.no_pyramid_cache else cache
    items = [(f, v) for f in train_files for v in range(1, args.variants + 1)]
    keys = {} if pyramid_cache is None else {f: pyramid_key(f) for f in train_files}   # once per file, not per step
    logf = open(out / "log.jsonl", "a")

    def validate_and_keep_best(message: str) -> None:
        """Validate, log the record (log.jsonl and ``message``) and, unless --watch-val, keep a new best as best.pt."""
        nonlocal best
        record = {"step": step, **validate(model, val_files, pyramid_cache)}
        logf.write(json.dumps(record) + "\n")
        logf.flush()
        log.info(message, record)
        if not args.watch_val and record["val_chamfer_m"] < best:
            best = record["val_chamfer_m"]
            save("best.pt", {"val": record})

    window: list[float] = []
    t_start = time.time() - elapsed
    model.train()
    while True:
        if args.steps is not None and step >= args.steps:
            break
        if args.minutes is not None and time.time() - t_start >= args.minutes * 60:
            break
        f, v = items[rng.integers(len(items))]
        arrays = load_sample(f, int(v), args.crop, pyramid_cache, keys.get(f))
        if arrays is None:
            continue
        feeds = to_tensors(arrays)
        for group in optimizer.param_groups:
            group["lr"] = args.lr * 0.5 ** (step / args.lr_half_life) * min(1.0, (step + 1) / 100)
        _, fine, coarse = model(feeds, feature_levels=args.feature_levels, xyz_step=args.xyz_step)
        cd_fine = chamfer(fine, feeds["points0"])
        cd_coarse = chamfer(coarse, feeds["points1"])
        loss = cd_fine + args.coarse_weight * cd_coarse
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        step += 1
        elapsed = time.time() - t_start
        window.append(cd_fine.item())
        if step % args.log_every == 0:
            record = {"step": step, "minutes": elapsed / 60, "chamfer_m": float(np.mean(window)),
                      "chamfer_coarse_m": cd_coarse.item(), "lr": optimizer.param_groups[0]["lr"]}
            window = []
            logf.write(json.dumps(record) + "\n")
            logf.flush()
            log.info("step %d  %.1f min  chamfer %.4f m  coarse %.4f m", step, elapsed / 60, record["chamfer_m"],
                     record["chamfer_coarse_m"])
        if val_files and step % args.val_every == 0:
            validate_and_keep_best("validation: %s")
        if step % args.save_every == 0:
            save("last.pt")
    save("last.pt")
    if val_files and step % args.val_every:
        validate_and_keep_best("final validation: %s")
        save("last.pt")
    logf.close()
    log.info("done: %d steps, %.1f min", step, elapsed / 60)
    return 0


if __name__ == "__main__":
    sys.exit(main())
