"""The command line: versions, help, and errors turned into an exit status with a message."""

from __future__ import annotations

import pytest

from voloc import __version__
from voloc.cli import main


def test_version_names_the_runtime_libraries(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert f"voloc {__version__}" in out
    for lib in ("numpy", "cv2", "onnxruntime"):
        assert f"\n{lib} " in out


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_library_errors_become_exit_status_1_with_the_file_named(tmp_path, capsys):
    missing = tmp_path / "nope.txt"
    assert main(["sim", "twin", "07", "--poses", str(missing), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "voloc: error:" in err and str(missing) in err
    assert not (tmp_path / "o").exists()


def test_a_setting_error_is_a_value_error_and_a_voloc_error():
    from voloc.errors import DatasetError, SettingError, VolocError

    assert issubclass(SettingError, ValueError) and issubclass(SettingError, VolocError)
    assert not issubclass(SettingError, DatasetError)   # no file is involved: the message names the setting
    with pytest.raises(ValueError, match="--seed"):      # every existing `except ValueError` still catches it
        raise SettingError("--seed must be a whole number >= 0, got -1")


@pytest.mark.parametrize("argv, option", [
    (["sim", "loop", "--length", "-5"], "--length"),
    (["sim", "loop", "--laps", "inf"], "--laps"),
    (["sim", "loop", "--seed", "-3"], "--seed"),
])
def test_a_setting_out_of_range_is_a_usage_error_exit_2(tmp_path, capsys, argv, option):
    """An option argparse's type lets through but the library refuses (a SettingError): exit status 2, as for
    argparse's own usage errors, with the option and its value named and nothing written."""
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("voloc: error: ") and option in err and argv[-1] in err and "Traceback" not in err, err
    assert not out.exists()


def _refusals():
    """(call, the setting its message names): a setting out of range in each module that checks one."""
    import numpy as np

    from voloc.camview import ViewConfig, drive_neighbours
    from voloc.checks import check_number
    from voloc.freespace import free_raster, raster_centres
    from voloc.index import DescriptorIndex
    from voloc.qpc import QPCConfig
    from voloc.route import Route
    from voloc.verify import CandidateSpectra, SequenceFilter, VerifyConfig
    from voloc.vo.tracker import VOConfig, config_from_preset

    pts = np.zeros((4, 3))
    return [
        (lambda: check_number("x", -1, True, 0), "x must be an integer >= 0"),
        (lambda: check_number("y", float("nan")), "y must be a finite number"),
        (lambda: VerifyConfig(top_k=-1), "VerifyConfig.top_k"),
        (lambda: VerifyConfig(cell_m=0.0), "VerifyConfig.cell_m"),
        (lambda: SequenceFilter(gamma=1.0), "gamma"),
        (lambda: CandidateSpectra(None, None, size=0), "size"),
        (lambda: QPCConfig(box_m=(40.0, 40.0)), "QPCConfig.box_m"),
        (lambda: VOConfig(camera_height_m=0.0), "VOConfig.camera_height_m"),
        (lambda: config_from_preset("nope"), "unknown VO preset"),
        (lambda: ViewConfig(voxel_m=-1.0), "ViewConfig.voxel_m"),
        (lambda: drive_neighbours([], [], [], max_link_m=0.0), "max_link_m"),
        (lambda: free_raster(pts, pts, cell_m=0.0), "cell_m"),
        (lambda: raster_centres(np.zeros((2, 2), bool), cell_m=float("nan")), "cell_m"),
        (lambda: Route.from_segments([], smooth=0), "smooth"),
        (lambda: Route(np.zeros((0, 2)), np.zeros((0, 2))).near(np.zeros((1, 2)), reach_m=-1.0), "reach_m"),
        (lambda: DescriptorIndex(np.ones((2, 4)), np.zeros((2, 3)), [0, 1], backend="gpu"), "backend"),
    ]


def test_settings_out_of_range_raise_setting_error_naming_the_setting():
    import re

    from voloc.errors import SettingError

    for call, named in _refusals():
        with pytest.raises(SettingError, match=re.escape(named)):
            call()


def test_eval_recall_refuses_bad_verifier_settings_by_name(tmp_path, capsys):
    for flag, value, field in (("--free-weight", "-1", "free_weight"), ("--route-gate", "nan", "route_gate_m")):
        argv = ["eval-recall", "--map", str(tmp_path / "none.vlmap"), "--queries", str(tmp_path), "--json",
                str(tmp_path / "r.json"), flag, value]
        assert main(argv) == 2
        assert field in capsys.readouterr().err
    assert main(["eval-recall", "--map", str(tmp_path / "none.vlmap"), "--queries", str(tmp_path), "--json",
                 str(tmp_path / "r.json"), "--verify-k", "-1"]) == 2
    assert "--verify-k must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_build_map_refuses_a_bad_max_range_by_name(tmp_path, capsys):
    seq = tmp_path / "sequences" / "00"
    for extra in (["--max-range", "nan"], ["--max-range", "inf"], ["--max-range", "2"],
                  ["--submaps", str(tmp_path), "--max-range", "80"]):
        argv = ["build-map", *([] if "--submaps" in extra else [str(seq)]), "--out", str(tmp_path / "m.vlmap"), *extra]
        assert main(argv) == 2
        assert "--max-range" in capsys.readouterr().err
    assert not (tmp_path / "m.vlmap").exists()


@pytest.mark.parametrize("extra, named", [(["--xyz-step", "-0.1"], "--xyz-step"),
                                          (["--xyz-step", "0.0001"], "too fine"),
                                          (["--xyz-step", "nan"], "--xyz-step"),
                                          (["--feature-levels", "300"], "--feature-levels"),
                                          (["--feature-levels", "-1"], "--feature-levels"),
                                          (["--submaps", "S", "--poses", "p.txt"], "--poses"),
                                          (["--views", "--no-descriptors"], "--views")])
def test_build_map_refuses_bad_or_conflicting_options_before_any_work(tmp_path, capsys, extra, named):
    """Refused by name with exit status 2 at once, not after every sub-map is encoded (nor silently ignored)."""
    seq = tmp_path / "sequences" / "00"
    extra = [str(tmp_path) if a == "S" else a for a in extra]
    argv = ["build-map", *([] if "--submaps" in extra else [str(seq)]), "--out", str(tmp_path / "m.vlmap"), *extra]
    assert main(argv) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "m.vlmap").exists()


def test_eval_recall_refuses_submaps_without_the_lidar_query_and_bench_query_an_empty_run(tmp_path, capsys):
    argv = ["eval-recall", "--map", str(tmp_path / "none.vlmap"), "--queries", str(tmp_path), "--json",
            str(tmp_path / "r.json"), "--submaps", str(tmp_path)]
    assert main(argv) == 2
    assert "--lidar" in capsys.readouterr().err
    for flag in ("--repeat", "--points"):
        assert main(["bench", "query", "--json", str(tmp_path / "q.json"), flag, "0"]) == 2
        assert "--repeat and --points must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists() and not (tmp_path / "q.json").exists()


def test_bench_query_times_a_sequence_that_has_no_poses(kitti_root, tmp_path):
    """The benchmark only times the clouds: a camera sequence without ground truth (KITTI 11-21) is fine."""
    import json

    seq = tmp_path / "sequences" / "04"
    seq.mkdir(parents=True)
    for name in ("image_0", "calib.txt", "times.txt"):
        (seq / name).symlink_to(kitti_root / "sequences" / "04" / name)
    out = tmp_path / "q.json"
    assert main(["bench", "query", "--seq", str(seq), "--json", str(out), "--repeat", "1"]) == 0
    assert json.loads(out.read_text())["clouds"] >= 1


def test_serve_refuses_a_bad_descriptor_weight(tmp_path, capsys):
    pytest.importorskip("uvicorn")
    pytest.importorskip("fastapi")
    (tmp_path / "m.vlmap").write_bytes(b"x")   # refused before the map is opened
    for value in ("-0.5", "nan"):
        assert main(["serve", str(tmp_path / "m.vlmap"), "--descriptor-weight", value]) == 2   # a usage error
        assert "--descriptor-weight must be >= 0" in capsys.readouterr().err
    for value in ("-5", "inf"):   # was a traceback, then a message naming the keyword in seconds
        assert main(["serve", str(tmp_path / "m.vlmap"), "--batch-window-ms", value]) == 2
        assert f"--batch-window-ms must be >= 0, got {float(value)}" in capsys.readouterr().err


def test_serve_with_several_workers_refuses_a_bad_map_before_starting_them(tmp_path, capsys, monkeypatch):
    """The workers opened the maps themselves, and uvicorn restarted each failed one for ever: the command never
    ended. Now the maps and the model are opened once here first; --max-body-bytes below 1 is refused too."""
    uvicorn = pytest.importorskip("uvicorn")
    pytest.importorskip("fastapi")
    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: pytest.fail("uvicorn started with a bad map"))
    (tmp_path / "m.vlmap").write_bytes(b"not a map" * 200)
    assert main(["serve", str(tmp_path / "m.vlmap"), "--workers", "2", "--aggregator", "none"]) == 1
    assert "m.vlmap" in capsys.readouterr().err
    for value in ("0", "-1"):
        assert main(["serve", str(tmp_path / "m.vlmap"), "--max-body-bytes", value]) == 2   # a usage error
        assert "--max-body-bytes must be >= 1" in capsys.readouterr().err


def _submap_folder(folder, n=3, empty=None, nan=None, absolute=None, frames=True):
    import numpy as np

    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for i in range(n):
        p = np.c_[rng.uniform(-19, 19, (3000, 2)), rng.uniform(-5, 5, 3000)].astype(np.float32)
        p = p[:0] if i == empty else p + (np.float32([100, 0, 0]) if i == absolute else 0)
        if i == nan:
            p[5, 0] = np.nan
        np.savez(folder / f"{i:05d}.npz", points=p, center=np.array([20.0 * i, 0, 0]), sequence="s",
                 **({"frame": 10 * i} if frames else {}))
    return folder


def test_build_map_from_sub_maps_skips_empty_ones_and_refuses_absolute_points_by_file(tmp_path, capsys):
    """Empty or NaN sub-maps stopped the run part-way with an error naming no file, absolute points were refused
    only after every sub-map was encoded, a missing frame (-1) was refused at the very end, and an --out folder
    that did not exist failed at the end naming a temporary file."""
    from voloc.mapfile import MapFile

    for kind, extra in (("empty", {"empty": 1}), ("nan", {"nan": 1})):
        out = tmp_path / "new" / f"{kind}.vlmap"
        assert main(["build-map", "--submaps", str(_submap_folder(tmp_path / kind, **extra)), "--out", str(out),
                     "--no-descriptors", "--no-progress"]) == 0
        assert "skipped sub-map 1" in capsys.readouterr().err
        with MapFile.open(out) as m:
            assert [s.id for s in m.segments] == [0, 2]
    out = tmp_path / "noframe.vlmap"
    assert main(["build-map", "--submaps", str(_submap_folder(tmp_path / "noframe", frames=False)), "--out",
                 str(out), "--no-descriptors", "--no-progress"]) == 0
    with MapFile.open(out) as m:
        assert [s.frame for s in m.segments] == [0, 1, 2]   # the files' order
    assert main(["build-map", "--submaps", str(_submap_folder(tmp_path / "abs", absolute=2)), "--out",
                 str(tmp_path / "abs.vlmap"), "--no-descriptors", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "00002.npz" in err and "outside the 40 x 40 x 15 m box" in err
    assert not (tmp_path / "abs.vlmap").exists()


def test_build_map_records_its_sources_as_absolute_paths(kitti_root, tmp_path, monkeypatch):
    """meta.source / meta.poses were stored as typed, so `bench storage` run from another folder could not find
    the originals."""
    from pathlib import Path

    from voloc.mapfile import MapFile

    monkeypatch.chdir(kitti_root)
    out = tmp_path / "m.vlmap"
    assert main(["build-map", "sequences/04", "--poses", "poses/04.txt", "--out", str(out), "--no-descriptors",
                 "--no-progress"]) == 0
    with MapFile.open(out) as m:
        meta = m.header["meta"]
    assert Path(meta["source"]) == (kitti_root / "sequences" / "04").resolve()
    assert Path(meta["poses"]) == (kitti_root / "poses" / "04.txt").resolve()


def test_bench_limits_and_durations_below_one_are_usage_errors(tmp_path, capsys):
    for argv in (["bench", "storage", "m.vlmap", "--json", "s.json", "--limit", "0"],
                 ["bench", "bandwidth", "--json", "b.json", "--limit", "0"],
                 ["bench", "load", "--json", "l.json", "--duration", "0"],
                 ["bench", "load", "--json", "l.json", "--clients", "-1"]):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2 and "must be" in capsys.readouterr().err


def test_json_reports_are_written_atomically_into_new_folders(tmp_path):
    import json

    from voloc.atomic import write_json

    path = tmp_path / "new" / "dir" / "r.json"
    write_json(path, {"a": 1.5})
    assert json.loads(path.read_text()) == {"a": 1.5} and sorted(p.name for p in path.parent.iterdir()) == ["r.json"]


def test_build_map_refuses_an_output_it_could_not_write_before_any_work(tmp_path, capsys):
    """--out a folder, or in a folder it cannot write, failed at the very end with a raw OSError naming a
    temporary file."""
    folder = _submap_folder(tmp_path / "sm")
    (tmp_path / "d.vlmap").mkdir()
    assert main(["build-map", "--submaps", str(folder), "--out", str(tmp_path / "d.vlmap"), "--force",
                 "--no-descriptors", "--no-progress"]) == 2
    assert "d.vlmap: is a folder" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert main(["build-map", "--submaps", str(folder), "--out", str(tmp_path / "file" / "m.vlmap"),
                 "--no-descriptors", "--no-progress"]) == 2
    assert "m.vlmap: its folder cannot be made" in capsys.readouterr().err


def test_a_closed_output_pipe_ends_the_command_without_a_traceback():
    """`voloc --version | head -0`: the reader is gone before voloc writes (it prints after ~0.4 s of imports)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "voloc.cli", "--version"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) in (0, 1) and "Traceback" not in err and "BrokenPipe" not in err


def test_build_map_records_how_a_sub_map_folder_was_cut(tmp_path):
    from voloc.gpccli import _folder_config

    assert _folder_config(tmp_path) is None                              # no DONE file
    (tmp_path / "DONE").write_text('{"config": {"max_range": 50.0, "voxel": 0.1}}')
    assert _folder_config(tmp_path) == {"max_range": 50.0, "voxel": 0.1}
    (tmp_path / "DONE").write_text("not json")
    assert _folder_config(tmp_path) is None


def test_eval_recall_client_refuses_verifier_settings_it_cannot_pass_on(tmp_path, capsys):
    argv = ["eval-recall", "--map", str(tmp_path / "none.vlmap"), "--queries", str(tmp_path), "--json",
            str(tmp_path / "r.json"), "--client", "--free-weight", "0.3"]
    assert main(argv) == 2
    assert "--client" in capsys.readouterr().err and not (tmp_path / "r.json").exists()
