"""The map file: round trip within the quantization step, random access, atomic writes, and bad input of every
kind (wrong magic, future version, truncation, a fuzz test of mutated files) raising MapFormatError only."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import struct

import numpy as np
import pytest

from voloc import mapfile
from voloc.cli import main
from voloc.errors import MapFormatError
from voloc.mapfile import MAGIC, PREAMBLE, PREAMBLE_SIZE, MapFile, Segment, read_map, verify_map, write_map

BOX = np.array([40.0, 40.0, 15.0])
CREATED = "2024-01-01T00:00:00+00:00"
MODELS = {
    "gpc_encoder": {"file": "gpc_encoder_int8.onnx", "sha256": "ab" * 32},
    "gpc_decoder": {"file": "gpc_decoder.onnx", "sha256": "cd" * 32},
    "aggregator": {"file": "aggregator.onnx", "sha256": "ef" * 32},
}


def make_inputs(n_segments=4, n_points=300, n_features=3, dim=16, seed=0):
    rng = np.random.default_rng(seed)
    segments = [Segment(id=10 + i, sequence="07" if i % 2 else "10", frame=5 * i, center=(20.0 * i, -3.25, 1.0 / 3))
                for i in range(n_segments)]
    points = []
    for i in range(n_segments):
        n = n_points + 7 * i
        xyz = rng.uniform(-BOX / 2, BOX / 2, size=(n, 3))
        xyz[:8] = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * BOX / 2  # the box corners, exactly
        feats = rng.normal(scale=[1.0, 5.0, 0.01][:n_features] or 1.0, size=(n, n_features))
        points.append(np.concatenate([xyz, feats], axis=1).astype(np.float32))
    desc = None
    if dim:
        desc = rng.normal(size=(n_segments, dim)).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return segments, points, desc


def write(path, n_segments=4, n_points=300, n_features=3, dim=16, **kwargs):
    segments, points, desc = make_inputs(n_segments, n_points, n_features, dim)
    kwargs.setdefault("map_id", "kitti-twin-07")
    kwargs.setdefault("created", CREATED)
    kwargs.setdefault("models", MODELS)
    report = write_map(path, segments, points, desc, **kwargs)
    return report, segments, points, desc


def map_bytes(tmp_path, **kwargs) -> bytes:
    path = tmp_path / "m.vlmap"
    write(path, **kwargs)
    return path.read_bytes()


def read_everything(data: bytes):
    with MapFile.from_bytes(data) as m:
        out = (m.header, m.segments, m.descriptors, [m.segment_points(i) for i in range(len(m))])
        problems = m.verify()
    return out, problems


def same(a, b) -> bool:
    (ha, sa, da, pa), (hb, sb, db, pb) = a, b
    return (ha == hb and sa == sb and np.array_equal(da, db)
            and len(pa) == len(pb) and all(np.array_equal(x, y) for x, y in zip(pa, pb)))


# ------------------------------------------------------------------------------------------------ round trip


def test_round_trip_within_quantization_step(tmp_path):
    path = tmp_path / "m.vlmap"
    report, segments, points, desc = write(path)
    assert report.segments == 4 and report.skipped == [] and report.bytes == path.stat().st_size
    with MapFile.open(path) as m:
        h = m.header
        assert m.map_id == "kitti-twin-07" and h["created"] == CREATED and m.format_version == 1
        assert h["box_size"] == [40.0, 40.0, 15.0] and h["grid_sizes"] == [0.1, 0.5, 1.0]
        assert h["models"] == MODELS and "gravity-aligned" in h["frame"]
        assert h["counts"] == {"segments": 4, "points": sum(len(p) for p in points), "descriptor_dim": 16,
                               "features": 3}
        assert h["descriptors"] == {"dtype": "float32", "l2_normalised": True}
        assert m.segments == segments
        np.testing.assert_array_equal(m.centers, np.array([s.center for s in segments]))
        np.testing.assert_array_equal(m.descriptors, desc)
        np.testing.assert_array_equal(m.point_counts, [len(p) for p in points])
        xyz_step = np.array(h["quantization"]["xyz"]["step"])
        f_step = np.array(h["quantization"]["features"]["step"])
        np.testing.assert_allclose(xyz_step, BOX / 65535)  # 0.61 mm horizontally, 0.23 mm vertically
        for i, original in enumerate(points):
            got = m.segment_points(i)
            assert got.dtype == np.float32 and got.shape == original.shape
            err = np.abs(got.astype(np.float64) - original)
            assert np.all(err[:, :3] <= xyz_step / 2 + 4e-6)
            assert np.all(err[:, 3:] <= f_step / 2 * (1 + 1e-6) + 1e-6 * np.abs(original[:, 3:]).max(axis=0))
        assert m.verify() == []
        assert m.index_of(12) == 2


def test_coarser_xyz_step_and_float16_descriptors(tmp_path):
    path = tmp_path / "m.vlmap"
    _, _, points, desc = write(path, xyz_step=0.01, descriptor_dtype="float16")
    with read_map(path) as m:
        assert m.header["quantization"]["xyz"]["step"] == [0.01, 0.01, 0.01]
        assert m.descriptors.dtype == np.float32
        np.testing.assert_allclose(m.descriptors, desc, atol=1e-3)
        for i, original in enumerate(points):
            assert np.abs(m.segment_points(i)[:, :3] - original[:, :3]).max() <= 0.005 + 4e-6
    with pytest.raises(ValueError, match="too fine"):
        write(tmp_path / "x.vlmap", xyz_step=1e-4)


def test_sorted_point_order_round_trips_the_same_points_and_is_smaller(tmp_path):
    rng = np.random.default_rng(3)
    # A city-like sub-map: a noisy ground grid and two walls, in random order.
    g = np.stack(np.meshgrid(np.arange(-19.5, 20), np.arange(-19.5, 20)), -1).reshape(-1, 2)
    ground = np.c_[g + rng.normal(0, 0.2, g.shape), rng.normal(-1.7, 0.05, len(g))]
    w = np.stack(np.meshgrid(np.arange(-19.5, 20), np.arange(-1.5, 6)), -1).reshape(-1, 2)
    walls = np.r_[np.c_[w[:, 0], 8 + rng.normal(0, 0.1, len(w)), w[:, 1]],
                  np.c_[w[:, 0], -8 + rng.normal(0, 0.1, len(w)), w[:, 1]]]
    xyz = np.clip(np.r_[ground, walls], -BOX / 2, BOX / 2)
    pts = np.c_[xyz, rng.normal(size=(len(xyz), 3))][rng.permutation(len(xyz))].astype(np.float32)
    segments = [Segment(0, "07", 0, (0, 0, 0)), Segment(1, "07", 9, (20, 0, 0))]
    points = [pts, pts[::-1].copy()]
    sizes = {}
    for order in ("keep", "sorted"):
        path = tmp_path / f"{order}.vlmap"
        sizes[order] = write_map(path, segments, points, None, map_id="m", created=CREATED, point_order=order).bytes
        with MapFile.open(path) as m:
            assert m.verify() == []
            for i, original in enumerate(points):
                got = m.segment_points(i)
                if order == "sorted":  # the same rows, in the order of their (x, y, z) codes
                    q = np.rint((original[:, :3].astype(np.float64) + BOX / 2) / (BOX / 65535))
                    original = original[np.lexsort((q[:, 2], q[:, 1], q[:, 0]))]
                assert np.abs(got[:, :3] - original[:, :3]).max() <= (BOX / 65535).max() / 2 + 4e-6
                assert np.abs(got[:, 3:] - original[:, 3:]).max() <= 0.05
    assert sizes["sorted"] < 0.9 * sizes["keep"]


def test_writes_are_reproducible(tmp_path):
    write(tmp_path / "a.vlmap")
    write(tmp_path / "b.vlmap")
    assert (tmp_path / "a.vlmap").read_bytes() == (tmp_path / "b.vlmap").read_bytes()


def test_empty_descriptors_and_no_features(tmp_path):
    path = tmp_path / "m.vlmap"
    _, segments, points, _ = write(path, dim=0, n_features=0)
    with MapFile.open(path) as m:
        assert m.descriptors.shape == (4, 0) and m.header["counts"]["descriptor_dim"] == 0
        assert m.n_features == 0 and m.segment_points(1).shape == (len(points[1]), 3)
        assert m.verify() == []


def test_random_access_reads_only_one_chunk(tmp_path):
    data = map_bytes(tmp_path)

    class CountingBytesIO(io.BytesIO):
        read_bytes = 0

        def read(self, n=-1):
            out = super().read(n)
            self.read_bytes += len(out)
            return out

    stream = CountingBytesIO(data)
    with read_map(stream) as m:
        stream.read_bytes = 0
        m.segment_points(2)
        chunk_length = int(m._lengths[2])
        assert stream.read_bytes == chunk_length < len(data) / 4

    # A corrupted chunk spoils only its own segment.
    info = MapFile.from_bytes(data).info()
    points_start = next(s["offset"] for s in info["sections"] if s["name"] == "points")
    bad = bytearray(data)
    bad[points_start + 5] ^= 0x40  # inside the first chunk
    with MapFile.from_bytes(bytes(bad)) as m:
        with pytest.raises(MapFormatError, match="segment 10 .*sha256 mismatch"):
            m.segment_points(0)
        m.segment_points(3)
        problems = m.verify()
        assert any("segment 10" in p for p in problems) and any("section points" in p for p in problems)


# ------------------------------------------------------------------------------------------- writer input


def test_empty_and_nan_segments_are_skipped_with_a_warning(tmp_path, caplog):
    segments, points, desc = make_inputs(5)
    points[1] = points[1][:0]
    points[3] = points[3].copy()
    points[3][7, 4] = np.nan
    path = tmp_path / "m.vlmap"
    with caplog.at_level(logging.WARNING, logger="voloc.mapfile"):
        report = write_map(path, segments, points, desc, map_id="m", created=CREATED)
    assert [sid for sid, _ in report.skipped] == [11, 13]
    messages = [r.getMessage() for r in caplog.records if r.name == "voloc.mapfile"]
    assert any("segment 11" in msg and "no points" in msg for msg in messages)
    assert any("segment 13" in msg and "NaN" in msg for msg in messages)
    with MapFile.open(path) as m:
        assert [s.id for s in m.segments] == [10, 12, 14]
        np.testing.assert_array_equal(m.descriptors, desc[[0, 2, 4]])
        assert len(m.segment_points(1)) == len(points[2])


def test_bad_writer_input_raises_value_error_and_writes_nothing(tmp_path):
    segments, points, desc = make_inputs(3)
    path = tmp_path / "m.vlmap"
    all_bad = [p[:0] for p in points]
    with pytest.raises(ValueError, match="all 3 segments were skipped"):
        write_map(path, segments, all_bad, desc, map_id="m")
    outside = [p.copy() for p in points]
    outside[1][0, 0] = 20.5
    with pytest.raises(ValueError, match="segment 11: .*outside"):
        write_map(path, segments, outside, desc, map_id="m")
    with pytest.raises(ValueError, match="duplicate segment id"):
        write_map(path, [segments[0]] * 3, points, desc, map_id="m")
    with pytest.raises(ValueError, match="centre is not finite"):
        write_map(path, [Segment(1, "07", 0, (np.nan, 0, 0))] + segments[1:], points, desc, map_id="m")
    with pytest.raises(ValueError, match="descriptors must be"):
        write_map(path, segments, points, desc[:2], map_id="m")
    with pytest.raises(ValueError, match="features"):
        write_map(path, segments, [points[0], points[1][:, :4], points[2]], desc, map_id="m")
    with pytest.raises(ValueError, match="segment 10: features are not on 16 uniform values"):
        write_map(path, segments, points, desc, map_id="m", feature_levels=16)   # raw tanh features
    for levels in (1, 257, 2.5):
        with pytest.raises(ValueError, match="feature_levels must be"):
            write_map(path, segments, points, desc, map_id="m", feature_levels=levels)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("levels", [2, 8, 16, 200])
def test_features_on_uniform_levels_are_stored_exactly(tmp_path, levels):
    """Snapped features are coded as their level's index, whatever the levels and the span of each channel
    (channels here miss the ends, so their min-max coding over 255 codes would be off by up to 1/255)."""
    segments, points, desc = make_inputs(3)
    step = 2.0 / (levels - 1)
    rng = np.random.default_rng(levels)
    snapped = [np.hstack([p[:, :3], (rng.integers(1, levels - 1 if levels > 2 else 2, (len(p), p.shape[1] - 3))
                                     * step - 1.0)]) for p in points]
    write_map(tmp_path / "m.vlmap", segments, snapped, desc, map_id="m", feature_levels=levels)
    with MapFile.open(tmp_path / "m.vlmap") as m:
        for i, want in enumerate(snapped):
            np.testing.assert_allclose(m.segment_points(i)[:, 3:], want[:, 3:], atol=1e-6)


def test_failed_write_keeps_the_old_file_and_leaves_no_temp_files(tmp_path, monkeypatch):
    path = tmp_path / "m.vlmap"
    write(path)
    good = path.read_bytes()
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600

    def boom(*args, **kwargs):
        raise OSError("disk full")

    for target in ("replace", "fsync"):
        with monkeypatch.context() as patch:
            patch.setattr(mapfile.os, target, boom)
            with pytest.raises(OSError, match="disk full"):
                write(path, n_segments=2, map_id="other")
        assert path.read_bytes() == good
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.vlmap"]
    with pytest.raises(FileNotFoundError):
        write(tmp_path / "missing" / "m.vlmap")


# ------------------------------------------------------------------------------------------------ bad input


def test_wrong_magic(tmp_path):
    data = map_bytes(tmp_path)
    for bad in (b"NOTAMAP!" + data[8:], b"\x89PNG\r\n\x1a\n" + b"\0" * 100, b"hello world\n", b"VOLOCMAX" + data[8:]):
        with pytest.raises(MapFormatError, match="not a voloc map"):
            MapFile.from_bytes(bad)
    with pytest.raises(MapFormatError, match="truncated"):
        MapFile.from_bytes(b"")


def test_future_version_is_refused_with_a_clear_message(tmp_path):
    data = bytearray(map_bytes(tmp_path))
    magic, version, flags, header_len = PREAMBLE.unpack(data[: PREAMBLE.size])
    data[: PREAMBLE.size] = PREAMBLE.pack(magic, version + 1, flags, header_len)
    # Re-sign the header so that only the version is wrong.
    data[PREAMBLE.size:PREAMBLE_SIZE] = hashlib.sha256(bytes(data[: PREAMBLE.size]) +
                                                       bytes(data[PREAMBLE_SIZE:PREAMBLE_SIZE + header_len])).digest()
    with pytest.raises(MapFormatError, match="format version 2 is newer than this reader supports"):
        MapFile.from_bytes(bytes(data))
    data[8:10] = struct.pack("<H", 0)
    with pytest.raises(MapFormatError, match="invalid format version 0"):
        MapFile.from_bytes(bytes(data))


def test_truncation_at_every_section_boundary(tmp_path):
    data = map_bytes(tmp_path)
    info = MapFile.from_bytes(data).info()
    boundaries = {0, 1, 7, 8, 10, 12, 16, PREAMBLE_SIZE - 1, PREAMBLE_SIZE, PREAMBLE_SIZE + info["header_bytes"]}
    for s in info["sections"]:
        boundaries |= {s["offset"], s["offset"] + s["length"]}
    boundaries |= {b + d for b in set(boundaries) for d in (-1, 1)}
    boundaries = sorted(b for b in boundaries if 0 <= b < len(data))
    assert len(boundaries) >= 20
    for cut in boundaries:
        with pytest.raises(MapFormatError, match="truncated"):
            read_everything(data[:cut])
    with pytest.raises(MapFormatError, match="unexpected bytes after the last section"):
        MapFile.from_bytes(data + b"\0")


def test_header_digest_covers_the_header(tmp_path):
    data = bytearray(map_bytes(tmp_path))
    i = data.index(b'"map_id":"kitti-twin-07"', PREAMBLE_SIZE) + 10
    data[i] = ord("K")
    with pytest.raises(MapFormatError, match="header sha256 mismatch"):
        MapFile.from_bytes(bytes(data))


def test_fuzz_mutated_and_truncated_files_raise_map_format_error_only(tmp_path):
    """10,000 mutated variants of a small map: each raises MapFormatError or reads back identical data."""
    data = map_bytes(tmp_path, n_segments=3, n_points=12, dim=8)
    original, problems = read_everything(data)
    assert problems == []
    data_start = PREAMBLE_SIZE + MapFile.from_bytes(data).info()["header_bytes"]
    rng = np.random.default_rng(1234)
    n = len(data)
    survived = raised = 0
    for trial in range(10_000):
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.integers(6)
            # Half the positions land in the data area (sections), which is smaller than the header here.
            lo = int(data_start) if rng.random() < 0.5 else 0
            pos = int(rng.integers(lo, max(len(buf), lo + 1)))
            if kind == 0:  # flip one bit
                if pos < len(buf):
                    buf[pos] ^= 1 << int(rng.integers(8))
            elif kind == 1:  # replace a byte
                if pos < len(buf):
                    buf[pos] = int(rng.integers(256))
            elif kind == 2:  # insert bytes
                buf[pos:pos] = rng.integers(0, 256, int(rng.integers(1, 5)), dtype=np.uint8).tobytes()
            elif kind == 3:  # delete bytes
                del buf[pos:pos + int(rng.integers(1, 5))]
            elif kind == 4:  # truncate
                del buf[int(rng.integers(0, n)):]
            else:  # overwrite a run with zeros or 0xff (a torn write)
                buf[pos:pos + int(rng.integers(1, 64))] = bytes([0 if rng.random() < 0.5 else 255]) * min(
                    int(rng.integers(1, 64)), max(len(buf) - pos, 0))
        if bytes(buf) == data:
            continue
        try:
            got, problems = read_everything(bytes(buf))
        except MapFormatError:
            raised += 1
            continue
        # Only possible if a mutation hit no covered byte, and then the data must be the original's.
        assert same(got, original) and problems == [], f"trial {trial}: wrong data from a mutated file"
        survived += 1
    assert raised >= 9_900
    assert survived == 0, "every byte of the file should be covered by a digest, magic, version or length check"


# ------------------------------------------------------------------------------------------------------- CLI


def test_cli_info(tmp_path, capsys):
    path = tmp_path / "m.vlmap"
    write(path)
    assert main(["map", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "kitti-twin-07" in out and "segments         4" in out and "gpc_encoder" in out and "points" in out
    assert main(["map", "info", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["map_id"] == "kitti-twin-07" and info["format_version"] == 1 and info["counts"]["segments"] == 4
    assert [s["name"] for s in info["sections"]] == ["segments", "descriptors", "points"]
    assert sum(s["length"] for s in info["sections"]) + PREAMBLE_SIZE + info["header_bytes"] == info["file_bytes"]


def test_cli_verify_ok_and_corrupted(tmp_path, capsys):
    path = tmp_path / "m.vlmap"
    write(path)
    assert main(["map", "verify", str(path)]) == 0
    assert capsys.readouterr().out.startswith("OK")

    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the last segment's points chunk
    bad = tmp_path / "bad.vlmap"
    bad.write_bytes(bytes(data))
    assert main(["map", "verify", str(bad)]) == 1
    captured = capsys.readouterr()
    assert "segment 13" in captured.out and "sha256 mismatch" in captured.out and "problem" in captured.err

    bad.write_bytes(bytes(data[:100]))
    assert main(["map", "verify", str(bad)]) == 1
    assert "truncated" in capsys.readouterr().out
    assert main(["map", "info", str(bad)]) == 1
    assert "truncated" in capsys.readouterr().err
    assert main(["map", "verify", str(tmp_path / "missing.vlmap")]) == 1
    assert "cannot read" in capsys.readouterr().out
    assert verify_map(path) == [] and verify_map(bytes(data)) != []


# ------------------------------------------- crafted files: valid digests, inconsistent content (a hostile writer)


def _split(data: bytes):
    """(header dict, {section name: stored bytes}) of a map file."""
    header_len = PREAMBLE.unpack(data[: PREAMBLE.size])[3]
    header = json.loads(data[PREAMBLE_SIZE:PREAMBLE_SIZE + header_len])
    start = PREAMBLE_SIZE + header_len
    stored = {s["name"]: data[start + s["offset"]:start + s["offset"] + s["length"]] for s in header["sections"]}
    return header, stored


def _assemble(header: dict, stored: dict, header_bytes: bytes | None = None) -> bytes:
    """A file with correct digests around whatever header and sections it is given (sections in stored order)."""
    blobs = [stored[name] for name in mapfile.SECTION_NAMES if name in stored]
    if isinstance(header, dict) and isinstance(header.get("sections"), list):
        pos = 0
        for s, blob in zip(header["sections"], blobs):
            if isinstance(s, dict):
                s.update(offset=pos, length=len(blob), sha256=hashlib.sha256(blob).hexdigest())
            pos += len(blob)
    if header_bytes is None:
        header_bytes = json.dumps(header).encode()
    pre = PREAMBLE.pack(MAGIC, 1, 0, len(header_bytes))
    return pre + hashlib.sha256(pre + header_bytes).digest() + header_bytes + b"".join(blobs)


def _zstd(obj) -> bytes:
    import zstandard

    raw = obj if isinstance(obj, bytes) else json.dumps(obj).encode()
    return zstandard.ZstdCompressor().compress(raw)


def _mutations():
    """Values a hostile or buggy writer might put in any field."""
    return [None, -1, 0, 2**70, 1.5, float("1e308"), "x", "", [], [1, 2, 3], {}, True]


def test_crafted_headers_with_valid_digests_raise_map_format_error(tmp_path):
    data = map_bytes(tmp_path, n_segments=3, n_points=12, dim=8)
    assert _assemble(*_split(data)) == _assemble(*_split(data))
    with pytest.raises(MapFormatError, match="not valid JSON"):
        MapFile.from_bytes(_assemble({}, {}, header_bytes=b"\xff\xfe{}"))
    with pytest.raises(MapFormatError, match="not valid JSON"):
        MapFile.from_bytes(_assemble({}, {}, header_bytes=b'{"x": NaN}'))
    with pytest.raises(MapFormatError, match="not valid JSON"):
        MapFile.from_bytes(_assemble({}, {}, header_bytes=b"[" * 100_000))
    with pytest.raises(MapFormatError, match="not a JSON object"):
        MapFile.from_bytes(_assemble({}, {}, header_bytes=b"[]"))

    # Every field of the header, replaced by each of a set of wrong values, then re-signed.
    header, stored = _split(data)
    original, _ = read_everything(data)

    def leaves(obj, path=()):
        if isinstance(obj, dict):
            for k, v in obj.items():
                yield from leaves(v, path + (k,))
        elif isinstance(obj, list) and obj and path[-1] != "sections":
            for i, v in enumerate(obj):
                yield from leaves(v, path + (i,))
        yield path

    outcomes = {"raised": 0, "read": 0}
    for path in set(leaves(header)):
        if not path or path[0] in ("created", "meta", "writer", "frame", "models", "grid_sizes", "descriptors"):
            continue  # free-form fields: any JSON value reads back as given
        if path[0] == "sections" and path[-1] in ("offset", "length", "sha256") and len(path) == 3:
            continue  # rewritten by _assemble
        for value in _mutations():
            h = json.loads(json.dumps(header))
            target = h
            for key in path[:-1]:
                target = target[key]
            if target[path[-1]] == value and type(target[path[-1]]) is type(value):
                continue
            target[path[-1]] = value
            try:
                got, _ = read_everything(_assemble(h, dict(stored)))
                outcomes["read"] += 1
                # Only the decoding parameters may change what reads back.
                assert same((original[0], *got[1:]), original) or path[0] == "quantization", path
            except MapFormatError:
                outcomes["raised"] += 1
    assert outcomes["raised"] > 200


def test_crafted_segment_tables_with_valid_digests_raise_map_format_error(tmp_path):
    import zstandard

    data = map_bytes(tmp_path, n_segments=3, n_points=12, dim=8)
    header, stored = _split(data)
    table = json.loads(zstandard.ZstdDecompressor().decompress(stored["segments"]))
    raised = 0
    for column in table:
        for row in range(3):
            for value in _mutations() + [[0.0, 0.0], [1, 2, 3, 4]]:
                t = json.loads(json.dumps(table))
                if t[column][row] == value:
                    continue
                t[column][row] = value
                raw = json.dumps(t).encode()
                h = json.loads(json.dumps(header))
                h["sections"][0]["raw_length"] = len(raw)
                try:
                    read_everything(_assemble(h, dict(stored, segments=_zstd(raw))))
                except MapFormatError:
                    raised += 1
    assert raised > 100

    # A zstd frame that declares another size than the header, or is not zstd at all.
    for blob in (_zstd(b"\0" * 10), b"not zstd at all"):
        with pytest.raises(MapFormatError, match="zstd"):
            MapFile.from_bytes(_assemble(json.loads(json.dumps(header)), dict(stored, descriptors=blob)))
