"""VOLocClient end to end on the real KITTI 04 excerpt: a map from its own LiDAR, queries from its images, a real
server on loopback. Online (descriptor and compressed-QPC modes) and offline must give the same answers."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.client import ClientConfig, LocalizationStatus, VOLocClient
from voloc.errors import CalibrationError, FrameError, MapNotFoundError


@pytest.fixture(scope="module")
def real04_map(kitti_root, tmp_path_factory):
    from voloc.cli import main

    out = tmp_path_factory.mktemp("client") / "real04.vlmap"
    assert main(["build-map", str(kitti_root / "sequences" / "04"), "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def served(real04_map):
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    from loopback import uvicorn_server
    from voloc.aggregate import Aggregator
    from voloc.server import create_app

    with uvicorn_server(create_app([real04_map], aggregator=Aggregator())) as url:
        yield url


def test_online_and_offline_give_the_same_top_k(kitti_root, real04_map, served):
    seq = kitti_root / "sequences" / "04"
    with VOLocClient(real04_map, mode="offline", config=ClientConfig(verify_k=0)) as client:
        offline = client.localize_all(seq)
    online = VOLocClient(f"{served}/v1/maps/04", mode="descriptor").localize_all(seq)
    qpc = VOLocClient(f"{served}/v1/maps/04", mode="qpc").localize_all(seq)
    assert len(offline) >= 1 and len(offline) == len(online) == len(qpc)
    for a, b, c in zip(offline, online, qpc):
        assert a.status is b.status is c.status is LocalizationStatus.OK
        assert [m.segment_id for m in a.top_k] == [m.segment_id for m in b.top_k]
        np.testing.assert_allclose([m.score for m in a.top_k], [m.score for m in b.top_k], atol=1e-5)
        assert a.map_id == b.map_id == "04" and a.map_version == b.map_version
        assert c.verified and c.top_k[0].verify_score is not None   # the server verified the cloud it got
        assert a.bytes_sent == 0 and 0 < b.bytes_sent <= 300 and b.bytes_received > 0
        assert b.bytes_sent < c.bytes_sent <= 30_000
        assert {"vo", "refine", "gpc", "aggregate", "request"} <= set(b.timings)
        assert a.position == a.top_k[0].position and a.frames[0] < a.frames[1]
        assert not a.verified and a.top_k[0].verify_score is None


def test_offline_verification_finds_the_real_drive_on_its_lidar_map(kitti_root, real04_map):
    """Real KITTI 04: the camera's query clouds verified against the map built from its own LiDAR. Each window's
    aligned position lies on the window's own stretch of road (measured 0.07-1.06 m off it, 2026-12-16), and its
    segment is a true place and its heading is the camera's; the descriptor alone answered segment 0 for every
    window (40 and 55 m off for two)."""
    from voloc.kitti import load_sequence
    from voloc.recallcli import map_from_cam

    seq_dir = kitti_root / "sequences" / "04"
    cams = map_from_cam(load_sequence(seq_dir))
    poses = cams[:, :3, 3]
    plain = VOLocClient(real04_map, mode="offline", config=ClientConfig(verify_k=0, top_k=10))
    alone = ClientConfig(verify_k=10, top_k=10, sequence_filter=False)   # each window on its own
    with plain, VOLocClient(real04_map, mode="offline", config=alone) as client:
        verified, descriptor = client.localize_all(seq_dir), plain.localize_all(seq_dir)
    assert len(descriptor) == len(verified) >= 2
    for a, b in zip(descriptor, verified):
        assert b.verified and "verify" in b.timings and not a.verified
        assert sorted(m.segment_id for m in b.top_k) == sorted(m.segment_id for m in a.top_k)
        scores = [m.verify_score for m in b.top_k]
        assert scores == sorted(scores, reverse=True) and all(0.0 <= v <= 1.0 for v in scores)
        assert b.position == b.top_k[0].aligned_position and b.segment_id == b.top_k[0].segment_id
        road = poses[b.frames[0]:b.frames[1] + 1, :2]
        assert np.linalg.norm(road - np.array(b.position[:2]), axis=1).min() < 2.0
        mid = (b.frames[0] + b.frames[1]) // 2
        assert np.linalg.norm(np.array(b.top_k[0].position[:2]) - poses[mid, :2]) < 25.0
        axis = cams[mid, :3, 2]   # the camera's heading in the map (measured within 0.8 degrees)
        assert abs(np.rad2deg(np.angle(np.exp(1j * (b.heading_rad - np.arctan2(axis[1], axis[0])))))) < 5.0
        assert a.heading_rad is None


def test_streaming_session_matches_the_batch_call(kitti_root, real04_map):
    from voloc.kitti import load_sequence

    seq = load_sequence(kitti_root / "sequences" / "04")
    with VOLocClient(real04_map, mode="offline", camera=seq.calib.K) as client:
        session = client.session()
        streamed = [r for i in range(len(seq)) if (r := session.add(seq.image(i))) is not None]
        while (last := session.flush()) is not None:
            streamed.append(last)
        batch = client.localize_all([seq.image(i) for i in range(len(seq))], camera=seq.calib.K)
        assert [r.segment_id for r in streamed] == [r.segment_id for r in batch]
        assert all(r.verified and r.sequence_filtered for r in streamed)   # offline: verified, then filtered
        # the windows chain: each after the first found its answer where the VO's travel put the last one
        assert streamed[0].sequence_support == 0.0 and all(r.sequence_support > 0 for r in streamed[1:])
        assert client.localize(seq.seq_dir).segment_id == batch[-1].segment_id


def test_bad_input(kitti_root, real04_map, tmp_path):
    frames = [np.zeros((100, 120), np.uint8)] * 3
    K = np.array([[100.0, 0, 60], [0, 100.0, 50], [0, 0, 1]])
    with VOLocClient(real04_map, mode="offline") as client:
        with pytest.raises(CalibrationError, match="intrinsics"):
            client.localize(frames)
        with pytest.raises(FrameError, match=r"^frame 1: size \(120, 90\) differs"):   # once, not "frame 1: frame 1:"
            client.localize([np.zeros((100, 120), np.uint8), np.zeros((90, 120), np.uint8)], camera=K)
        short = client.localize(frames, camera=K)
    assert short.status is LocalizationStatus.NO_QUERY and "window" in short.reason
    with pytest.raises(CalibrationError):
        VOLocClient(real04_map, mode="offline", camera=np.eye(2))
    with pytest.raises(ValueError, match="mode"):
        VOLocClient(real04_map, mode="telepathy")
    with pytest.raises(ValueError, match="verify_k"):
        VOLocClient(real04_map, mode="offline", config=ClientConfig(verify_k=-1))
    for top_k in (0, -1, 2.5):   # 0 answered OK with no answer, -1 dropped the last match, 2.5 failed after the VO
        with pytest.raises(ValueError, match="ClientConfig.top_k must be an integer >= 1"):
            VOLocClient(real04_map, mode="offline", config=ClientConfig(top_k=top_k))
    with pytest.raises(ValueError, match="descriptor_weight"):
        VOLocClient(real04_map, mode="offline", config=ClientConfig(descriptor_weight=float("nan")))
    with VOLocClient(real04_map, mode="offline") as weighted:   # the tie-breaker is on by default (0.2)
        assert weighted.verifier.config.descriptor_weight == 0.2
        assert weighted.verifier.screener.config.descriptor_weight == 0.0   # the coarse screen: fits alone
    with VOLocClient(real04_map, mode="offline", config=ClientConfig(descriptor_weight=0)) as plain:
        assert plain.verifier.config.descriptor_weight == 0.0
    with pytest.raises(MapNotFoundError):
        VOLocClient(tmp_path / "missing.vlmap", mode="offline")


def test_client_config_refuses_bad_settings_when_made():
    from voloc.errors import SettingError

    bad = [({"top_k": 0}, "ClientConfig.top_k must be an integer >= 1"), ({"verify_k": -1}, "verify_k"),
           ({"screen_k": -5}, "ClientConfig.screen_k"), ({"screen_k": 2.5}, "screen_k"),
           ({"descriptor_weight": -1}, "ClientConfig.descriptor_weight"),
           ({"descriptor_weight": float("nan")}, "descriptor_weight"), ({"threads": -1}, "threads"),
           ({"retries": -1}, "retries"), ({"camera_height_m": 0}, "camera_height_m"),
           ({"descriptor_dtype": "int4"}, "descriptor_dtype"), ({"timeout": (3, -1)}, "timeout"),
           ({"timeout": "fast"}, "timeout"), ({"timeout": (1, 2, 3)}, "timeout"), ({"timeout": (5,)}, "timeout"),
           ({"timeout": [3, 30]}, "timeout"), ({"timeout": float("inf")}, "timeout")]
    for kwargs, message in bad:
        with pytest.raises(SettingError, match=message):
            ClientConfig(**kwargs)
    for timeout in (10.0, np.int64(10), None, (3.05, None), (3, 30)):   # what requests takes
        assert ClientConfig(timeout=timeout).timeout is timeout
    ok = ClientConfig(top_k=np.int64(3), screen_k=400.0, retries=2.0, descriptor_weight=0)
    assert ok.top_k == 3 and ok.screen_k == 400 and type(ok.screen_k) is int and ok.retries == 2


def test_a_client_checks_its_config_again_when_it_takes_it(real04_map):
    from voloc.errors import SettingError

    config = ClientConfig()
    config.top_k = 0   # top_k 0 answered OK with no answer, -1 dropped the last match
    with pytest.raises(SettingError, match="ClientConfig.top_k"):
        VOLocClient(real04_map, mode="offline", config=config)


def test_answer_entries_with_bad_peaks_are_refused_by_name():
    from voloc.client import Match

    entry = {"segment_id": 3, "position": [0, 0, 4], "score": 0.5, "verify_score": 0.4,
             "aligned_position": [1, 2, 4], "aligned_yaw": 0.1, "aligned_peaks": [[0.4, 1, 2]]}
    with pytest.raises(ValueError, match="aligned_peaks"):
        Match.from_dict(entry)
    assert Match.from_dict({**entry, "aligned_peaks": [[0.4, 1, 2, 0.1]]}).aligned_peaks == ((0.4, 1.0, 2.0, 0.1),)


def test_the_offline_client_snaps_queries_as_its_map_was_built(real04_map):
    from voloc.aggregate import map_grid, snap_to_map_grid
    from voloc.mapfile import MapFile

    with MapFile.open(real04_map) as m:
        grid = map_grid(m.header)
    assert grid == {"xyz_step": (1 / 32,) * 3, "origin": (-20.0, -20.0, -7.5), "feature_levels": 16}
    with VOLocClient(real04_map, mode="offline") as client:
        assert client.encoder.grid == grid
        rng = np.random.default_rng(0)
        xyz, f = rng.uniform(-19, 19, (50, 3)), rng.uniform(-1, 1, (50, 3))
        np.testing.assert_array_equal(np.hstack(snap_to_map_grid(xyz, f, **grid)),
                                      np.hstack(snap_to_map_grid(xyz, f)))   # the defaults: the same grid


def test_a_flushed_window_reports_the_vo_time_it_took():
    """The last, partial window is built and refined in flush(): its "vo" timing is that time less the refine,
    as for the windows add() builds (it was the frames' time less a refine it never held: often negative)."""
    import time
    from types import SimpleNamespace

    from voloc.client import LocalizationResult, LocalizationSession

    class Stream:
        def flush(self):
            time.sleep(0.05)   # 50 ms: the VO result, the window, then its refine (40 ms of it)
            return SimpleNamespace(refine_ms=40.0)

    session = LocalizationSession.__new__(LocalizationSession)
    session._stream, session._sequence, session._vo_ms = Stream(), None, 3.0
    session.client = SimpleNamespace(query=lambda qpc, hypotheses: LocalizationResult(LocalizationStatus.OK))
    vo = session.flush().timings["vo"]
    assert 3.0 + 50.0 - 40.0 <= vo < 3.0 + 50.0   # the frames' 3 ms + the flush's own work less its refine


def test_window_sequence_chains_answers_without_peaks():
    """Answers from a server that sends no aligned_peaks still chain: each match's aligned fit is its one peak. The
    second window's runner-up continues the first window's answer by the VO's 20 m, so it wins."""
    from voloc.client import LocalizationResult, LocalizationStatus, Match, WindowSequence
    from voloc.qpc import QPC

    def qpc(x):
        return QPC(np.zeros((0, 3)), np.array([x, 0.0, 0.0]), np.eye(3), (0, 1), np.array([0]), 0, 0.0,
                   {"vo_segments": 1, "heading_box_rad": 0.0})

    def result(*fits):
        top = [Match(i, (0.0, 0.0, 4.0), 0.5, score, (x, y, 4.0), 0.0) for i, (score, x, y) in enumerate(fits)]
        return LocalizationResult(LocalizationStatus.OK, top_k=list(top), hypotheses=list(top))

    seq = WindowSequence(top_k=5)
    first = result((0.6, 0.0, 0.0), (0.5, 300.0, 0.0))
    seq.apply(first, qpc(0.0))
    assert first.sequence_filtered and first.position[:2] == (0.0, 0.0)
    second = result((0.7, 500.0, 0.0), (0.55, 20.0, 0.0))
    seq.apply(second, qpc(20.0))
    assert second.segment_id == 1 and second.position[:2] == (20.0, 0.0) and second.sequence_support > 0.4


def test_client_recall_counts_what_a_session_answers(kitti_root, real04_map):
    """``voloc eval-recall --client``: the client's windows on real 04 (three, as a session makes them), each
    scored against the camera halfway along its true travel; all three are on their own stretch of road."""
    from voloc.kitti import load_sequence
    from voloc.recallcli import client_recall, map_from_cam

    seq = kitti_root / "sequences" / "04"
    out = client_recall(real04_map, seq, map_from_cam(load_sequence(seq)))
    assert out["client_windows"] == 3
    frames = out["details"]["client_windows_frames"]
    assert all(a < b for a, b in frames) and [a for a, _ in frames] == sorted(a for a, _ in frames)
    assert out["client_recall_at_1"] == out["client_session_recall_at_1"] == 100.0
    assert out["client_recall_at_5"] == out["client_session_recall_at_5"] == 100.0
