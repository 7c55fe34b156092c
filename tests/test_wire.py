"""The request bodies of the wire format: sizes, round trips and the refusal of malformed bodies."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import zstandard

from voloc import wire
from voloc.errors import WireFormatError


def _unit(rng, d=256):
    v = rng.normal(size=d)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("dtype, size", [("int8", 268), ("float16", 520), ("float32", 1032)])
def test_descriptor_body_sizes_and_round_trip(dtype, size):
    v = _unit(np.random.default_rng(0))
    body = wire.encode_descriptor_request(v, top_k=7, dtype=dtype)
    assert len(body) == size == wire.descriptor_body_size(256, dtype)
    with_prior = wire.encode_descriptor_request(v, top_k=7, prior=((1.5, -2.0, 3.0), 50.0), dtype=dtype)
    assert len(with_prior) == size + 16 <= (300 if dtype == "int8" else 2000)
    req = wire.decode_descriptor_request(with_prior)
    assert req.top_k == 7 and req.dtype == dtype
    assert req.prior == wire.Prior((1.5, -2.0, 3.0), 50.0)
    cosine = float(req.descriptor @ v / np.linalg.norm(req.descriptor))
    assert cosine > {"int8": 0.9999, "float16": 0.999999, "float32": 0.9999999}[dtype]
    assert np.array_equal(wire.as_sent(v, dtype), wire.decode_descriptor_request(body).descriptor)


def test_int8_error_is_at_most_half_a_step():
    v = _unit(np.random.default_rng(1))
    got = wire.as_sent(v, "int8")
    step = np.max(np.abs(v)) / 127
    assert np.max(np.abs(got - v)) <= step / 2 + 1e-7


def test_descriptor_encoder_refuses_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        wire.encode_descriptor_request([0.1, float("nan")])
    with pytest.raises(ValueError, match="top_k"):
        wire.encode_descriptor_request([0.1, 0.2], top_k=0)
    with pytest.raises(ValueError, match="radius"):
        wire.encode_descriptor_request([0.1, 0.2], prior=((0, 0, 0), -1))
    with pytest.raises(ValueError, match="dtype"):
        wire.encode_descriptor_request([0.1, 0.2], dtype="int4")


def test_encoders_refuse_what_the_wire_cannot_carry():
    """Values finite in float64 but not as the float32 / float16 the wire sends: they raised a raw struct
    OverflowError, or were sent and refused by the server as NaN / a zero radius."""
    pts = np.zeros((40, 6), np.float32)
    for prior in (((0, 0, 0), 1e39), ((1e39, 0, 0), 10.0), ((0, 0, 0), 1e-46)):
        with pytest.raises(ValueError, match="as float32"):
            wire.encode_descriptor_request([0.1, 0.2], prior=prior)
        with pytest.raises(ValueError, match="as float32"):
            wire.encode_qpc_request(pts, prior=prior)
    with pytest.raises(ValueError, match="float16's range"):
        wire.encode_descriptor_request([1e6, 0.2], dtype="float16")
    with pytest.raises(ValueError, match="float32's range"):
        wire.encode_descriptor_request([1e39, 0.2], dtype="float32")
    assert wire.decode_descriptor_request(wire.encode_descriptor_request([1e6, 0.2])).descriptor.argmax() == 0


def test_descriptor_decoder_names_what_is_wrong():
    good = wire.encode_descriptor_request(_unit(np.random.default_rng(2)), dtype="float32")
    cases = {
        b"VD": "shorter than",
        b"XX" + good[2:]: "magic",
        good[:2] + b"\x09" + good[3:]: "wire version 9",
        good[:3] + b"\x07" + good[4:]: "dtype code 7",
        good[:4] + b"\x80" + good[5:]: "flags",
        good[:-1]: "whole number",
        good[:6] + struct.pack("<H", 0) + good[8:]: "top_k",
        good[:-4] + struct.pack("<f", float("nan")): "NaN",
    }
    for body, message in cases.items():
        with pytest.raises(WireFormatError, match=message):
            wire.decode_descriptor_request(body)
    int8 = bytearray(wire.encode_descriptor_request([0.5, -0.25]))
    int8[8:12] = struct.pack("<f", float("inf"))
    with pytest.raises(WireFormatError, match="scale"):
        wire.decode_descriptor_request(bytes(int8))


def test_json_form_is_validated_like_the_binary_one():
    req = wire.descriptor_request_from_json({"descriptor": [1.0, 0.0], "top_k": 3,
                                             "prior": {"center": [1, 2, 3], "radius": 9}})
    assert req.top_k == 3 and req.prior == wire.Prior((1.0, 2.0, 3.0), 9.0)
    for bad, message in [({"descriptor": [1.0, float("nan")]}, "NaN"), ({"descriptor": "abc"}, "list of numbers"),
                         ({"descriptor": [1.0], "top_k": 1000}, "top_k"), ({"descriptor": [1.0], "x": 1}, "unknown"),
                         ({"descriptor": [1.0], "prior": {"center": [0, 0]}}, "prior"),
                         ({"descriptor": [1.0, 10 ** 400]}, "out of range"), ({"descriptor": [1.0, 1e300]}, "float32"),
                         ({"descriptor": [1.0], "prior": {"center": [10 ** 400, 0, 0], "radius": 5}}, "prior"),
                         ({"descriptor": [1.0], "prior": {"center": [0, 0, 0], "radius": 10 ** 400}}, "prior")]:
        with pytest.raises(WireFormatError, match=message):
            wire.descriptor_request_from_json(bad)


def _query_cloud(rng, n=3000):
    """Points like the GPC encoder's output: barycentres of occupied 1 m cells in the query box + 3 features
    on the 16 levels the shipped model was trained with."""
    cells = rng.permutation(np.stack(np.meshgrid(np.arange(-20, 20), np.arange(-20, 20), np.arange(-3, 5),
                                                 indexing="ij"), -1).reshape(-1, 3))[:n]
    xyz = cells + rng.uniform(0.1, 0.9, cells.shape)
    features = np.round(rng.uniform(-1, 1, (n, 3)) * 7.5) / 7.5
    return np.hstack([xyz, features])


def test_qpc_round_trip_within_the_quantization_and_under_30_kb():
    rng = np.random.default_rng(3)
    pts = _query_cloud(rng, 3000)
    body = wire.encode_qpc_request(pts, top_k=4, prior=((10, 20, 0), 30))
    assert len(body) <= 30_000
    req = wire.decode_qpc_request(body)
    assert req.top_k == 4 and req.prior == wire.Prior((10.0, 20.0, 0.0), 30.0)
    assert req.xyz.shape == (3000, 3) and req.features.shape == (3000, 3)
    # The order is not kept (points are sorted): match the points by their 1 m cell (one point per cell, 0.1 m
    # or more from its faces, far more than the quantization error).
    got = np.hstack([req.xyz, req.features]).astype(np.float64)

    def by_cell(a):
        return a[np.lexsort(np.floor(a[:, :3]).T[::-1])]

    got, want = by_cell(got), by_cell(pts)
    assert np.max(np.abs(got[:, :3] - want[:, :3])) <= wire.DEFAULT_QPC_XYZ_STEP / 2 + 1e-5
    assert np.all(np.abs(got[:, 3:] - want[:, 3:]) <= 1 / 255 + 1e-6)  # features in [-1, 1]: steps of 2/255
    wide = pts.copy()
    wide[:, 3] *= 3  # a feature beyond [-1, 1]: per-channel range instead
    got = wire.decode_qpc_request(wire.encode_qpc_request(wide)).features[:, 0]
    assert np.allclose(np.sort(got), np.sort(wide[:, 3]), atol=(wide[:, 3].max() - wide[:, 3].min()) / 510 + 1e-5)


def test_qpc_extent_too_large_for_the_step_coarsens_it():
    pts = np.array([[0.0, 0, 0, 1, 2, 3], [5000.0, 0, 0, 1, 2, 3]])
    req = wire.decode_qpc_request(wire.encode_qpc_request(pts))
    assert np.allclose(np.sort(req.xyz[:, 0]), [0, 5000], atol=0.1)


def test_qpc_decoder_refuses_malformed_bodies():
    good = wire.encode_qpc_request(_query_cloud(np.random.default_rng(4), 100))
    for body, message in [(good[:10], "shorter than"), (b"XX" + good[2:], "magic"),
                          (good[:-5], "zstd|decompress"), (good[:8] + struct.pack("<I", 0) + good[12:], "points"),
                          (good[:8] + struct.pack("<I", 101) + good[12:], "declares")]:
        with pytest.raises(WireFormatError, match=message):
            wire.decode_qpc_request(body)
    with pytest.raises(ValueError, match="NaN"):
        wire.encode_qpc_request(np.full((3, 6), np.nan))


def test_qpc_points_snapped_like_the_map_arrive_exactly():
    """xyz on the 1/32 m grid and features on 16 levels in [-1, 1] (what voloc build-map stores, and what the
    client's aggregator sees) are decoded bit for bit, so the server describes exactly what the client would."""
    rng = np.random.default_rng(6)
    xyz = (np.round(rng.uniform(-20, 20, (2000, 3)) * 32) / 32).astype(np.float32)
    levels = np.round((rng.uniform(-1, 1, (2000, 3)) + 1) / (2 / 15)) * (2 / 15) - 1
    features = levels.astype(np.float32)
    req = wire.decode_qpc_request(wire.encode_qpc_request(np.hstack([xyz, features])))
    got = np.hstack([req.xyz, req.features])
    want = np.hstack([xyz, features])
    order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    assert np.array_equal(order(got), order(want))


def test_qpc_heading_and_path_travel_with_a_prior_and_without():
    pts = _query_cloud(np.random.default_rng(5), 200)
    plain = wire.decode_qpc_request(wire.encode_qpc_request(pts))
    assert plain.heading is None and plain.path is None
    path = np.array([[-20.0, 0.5], [-10.0, 0.25], [0.0, 0.0], [10.0, -0.5], [19.5, -1.0]])
    for prior in (None, ((1, 2, 3), 40)):
        for sent in (None, path):
            body = wire.encode_qpc_request(pts, prior=prior, heading=7.0, path=sent)   # wrapped into [-pi, pi]
            req = wire.decode_qpc_request(body)
            assert req.heading == pytest.approx(7.0 - 2 * np.pi, abs=1e-6)
            assert (req.prior is None) == (prior is None)
            if sent is None:
                assert req.path is None
            else:
                np.testing.assert_array_equal(req.path, path)   # these values are exact in float32
            np.testing.assert_array_equal(np.sort(req.xyz, axis=0), np.sort(plain.xyz, axis=0))
    for bad in [{"heading": float("nan")}, {"path": path}, {"heading": 0.0, "path": np.zeros((17, 2))},
                {"heading": 0.0, "path": [[0.0, np.inf]]}]:
        with pytest.raises(ValueError, match="heading|path"):
            wire.encode_qpc_request(pts, **bad)
    body = wire.encode_qpc_request(pts, heading=0.5, path=path)
    at = body.index(struct.pack("<fB", 0.5, 5))
    with pytest.raises(WireFormatError, match="heading"):
        wire.decode_qpc_request(body[:at] + struct.pack("<f", float("inf")) + body[at + 4:])
    with pytest.raises(WireFormatError, match="path"):
        wire.decode_qpc_request(body[:at + 4] + bytes([200]) + body[at + 5:])


def test_qpc_free_space_travels_exactly_and_bad_rasters_are_refused():
    pts = _query_cloud(np.random.default_rng(6), 200)
    free = np.zeros((80, 80), bool)
    free[10:70, 35:45] = True            # a street's free band
    free[3, 77] = True                   # and one odd cell
    for heading in (None, 0.25):
        body = wire.encode_qpc_request(pts, heading=heading, free=free)
        req = wire.decode_qpc_request(body)
        np.testing.assert_array_equal(req.free, free)
        assert req.free_cell_m == 0.5 and (req.heading is None) == (heading is None)
    assert len(body) - len(wire.encode_qpc_request(pts, heading=0.25)) < 100   # a band compresses to little
    plain = wire.decode_qpc_request(wire.encode_qpc_request(pts))
    assert plain.free is None and plain.free_cell_m is None
    for bad in [np.zeros((80, 79), bool), np.zeros((80, 80), np.uint8), np.zeros((256, 256), bool)]:
        with pytest.raises(ValueError, match="free"):
            wire.encode_qpc_request(pts, free=bad)
    body = wire.encode_qpc_request(pts, free=free)
    head = wire._FREE.pack(80, 0.5, 0)[:5]
    at = body.index(head)
    with pytest.raises(WireFormatError, match="free-space"):   # a side that the bits do not fill
        wire.decode_qpc_request(body[:at] + bytes([81]) + body[at + 1:])
    with pytest.raises(WireFormatError, match="free-space"):   # a negative cell
        wire.decode_qpc_request(body[:at + 1] + struct.pack("<f", -0.5) + body[at + 5:])
    with pytest.raises(WireFormatError, match="free-space"):   # ends inside the raster
        wire.decode_qpc_request(body[:at + 10])
    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(bytes(1 << 20))   # claims 1 MB, not 800 B
    _, _, length = wire._FREE.unpack_from(body, at)
    forged = body[:at] + wire._FREE.pack(80, 0.5, len(bomb)) + bomb + body[at + wire._FREE.size + length:]
    with pytest.raises(WireFormatError, match="declares 1048576"):
        wire.decode_qpc_request(forged)
    for cell in (1e-50, 1e39, float("nan")):   # zero, inf or nan once it is a float32
        with pytest.raises(ValueError, match="free"):
            wire.encode_qpc_request(pts, free=free, free_cell_m=cell)
