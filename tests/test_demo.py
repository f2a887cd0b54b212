"""fapc demo: the whole job on a tiny scan through a real embedded server, and its parts."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fapc.cli import main as fapc_main
from fapc.client import read_ply
from fapc.client._codec import FrameResult, MapData
from fapc.client._demo_report import StreamStats, figures
from fapc.client._topview import picture, top_view
from fapc.data.labels import CLASS_NAMES, nyu40_to_class
from fapc.data.synthetic import SyntheticScan

TUM = Path(__file__).resolve().parents[2] / "shared/data/tum_rgbd_fr1_xyz"
TINY = ["--frames", "5", "--size", "80x60", "--weights", "untrained", "--no-progress"]


def reference_top_view(xyz: np.ndarray, rgb: np.ndarray, bounds: np.ndarray, cell: float
                       ) -> np.ndarray:
    """Point by point: a cell shows its highest point (first one on ties)."""
    w, h = np.maximum(np.ceil((bounds[1] - bounds[0]) / cell).astype(int), 1)
    image = np.full((h, w, 3), 255, np.uint8)
    best = np.full((h, w), -np.inf)
    for p, c in zip(xyz, rgb, strict=True):
        i, j = np.floor((p[:2] - bounds[0]) / cell).astype(int)
        if 0 <= i < w and 0 <= j < h and p[2] > best[h - 1 - j, i]:
            best[h - 1 - j, i] = p[2]
            image[h - 1 - j, i] = c
    return image


@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_top_view_matches_a_point_by_point_reference(n: int) -> None:
    rng = np.random.default_rng(n)
    xyz = rng.uniform(-1, 2, (n, 3)).astype(np.float32)
    xyz[: n // 3, :2] = xyz[n // 3: 2 * (n // 3), :2]  # shared cells, different heights
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    bounds = np.array([[-0.5, -0.8], [1.5, 1.7]])  # some points fall outside
    for cell in (0.1, 0.37):
        np.testing.assert_array_equal(top_view(xyz, rgb, bounds, cell),
                                      reference_top_view(xyz, rgb, bounds, cell))


def _result(frame_index: int, label_image: np.ndarray) -> FrameResult:
    empty = np.zeros(0, np.float32)
    return FrameResult(frame_index, 0.0, "processed", np.zeros(0, np.int64),
                       np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), empty,
                       label_image, {"total": 1.0}, 0, 0, latency_ms=1.0)


def test_ground_truth_as_prediction_scores_one() -> None:
    scan = SyntheticScan(seed=4, num_frames=2, width=64, height=48)
    stats = StreamStats()
    for frame in scan:
        perfect = nyu40_to_class(frame.label).astype(np.uint8)
        result = _result(frame.index, perfect)
        stats.add(result, frame)
    empty_map = MapData(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                        np.zeros(0, np.uint8), np.zeros(0, np.float32), np.zeros(0, np.int32))
    fig = figures(stats, empty_map, None)
    assert fig["labelled_frames"] == 2
    assert fig["iou_2d"]["miou"] == pytest.approx(1.0)
    assert fig["iou_2d"]["pixel_accuracy"] == pytest.approx(1.0)
    assert all(v == pytest.approx(1.0) for v in fig["iou_2d"]["iou"].values())


def test_demo_on_a_tiny_synthetic_scan(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    assert fapc_main(["demo", *TINY, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    record = json.loads((out / "demo.json").read_text())
    assert record["processed"] == 5 and record["error"] is None
    # the map written as PLY is the server's map
    ply = read_ply(out / "map.ply")
    assert len(ply) == record["map_points"] > 0
    assert set(np.unique(ply["label"])) <= set(range(20))
    assert (out / "topview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the printed mIoU leads with the mean over the classes in the ground truth, then
    # the mean that also counts the classes only predicted; the picture says the same
    iou = record["iou_2d"]
    lead = re.search(r"2D mIoU\s+([0-9.]+) over the (\d+) classes in the ground truth", text)
    assert float(lead.group(1)) == pytest.approx(iou["miou_gt_classes"], abs=5e-4)
    assert int(lead.group(2)) == iou["classes_in_gt"]
    extra = iou["classes_in_mean"] - iou["classes_in_gt"]
    other = f"{iou['miou']:.3f} counting also the {extra} classes predicted but not in the scan"
    assert (other in text) == (extra > 0)
    title = Image.open(out / "topview.png").text["Title"]
    assert title.splitlines()[1] == f"2D mIoU {lead.group(1)} over the {lead.group(2)} " \
        "classes in the ground truth"
    assert (other in title) == (extra > 0)
    assert 0.0 <= iou["miou"] <= 1.0 and 0.0 < iou["coverage"] <= 1.0
    assert iou["miou"] == pytest.approx(np.mean(list(iou["iou"].values())))
    assert iou["classes_in_mean"] == len(iou["iou"]) >= iou["classes_in_gt"] >= 1
    # the ground-truth-only mean leaves out the classes that were only predicted
    gt_classes = set(np.unique(nyu40_to_class(np.concatenate(
        [f.label.ravel() for f in SyntheticScan(seed=0, num_frames=5, width=80, height=60)]))))
    in_gt = [v for k, v in iou["iou"].items() if CLASS_NAMES.index(k) in gt_classes]
    assert iou["classes_in_gt"] == len(in_gt)
    assert iou["miou_gt_classes"] == pytest.approx(np.mean(in_gt))
    assert record["labelled_frames"] == 5
    lat = record["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert 0 < record["server_label_image_ms"] < record["server_pipeline_ms"]
    assert "FPS" in text and "UNTRAINED" in text and "of it the label image" in text


@pytest.mark.skipif(not TUM.is_dir(), reason=f"TUM sample sequence absent at {TUM}")
def test_demo_on_tum_has_a_map_and_picture_but_no_miou(tmp_path, capsys) -> None:
    out = tmp_path / "tum"
    args = ["demo", "--data", str(TUM), "--frames", "3", "--stride", "5", "--size", "80x60",
            "--weights", "untrained", "--no-progress", "--out", str(out)]
    assert fapc_main(args) == 0
    text = capsys.readouterr().out
    record = json.loads((out / "demo.json").read_text())
    assert record["iou_2d"] is None and record["labelled_frames"] == 0
    assert record["processed"] + record["skipped"] == 3
    assert len(read_ply(out / "map.ply")) == record["map_points"] > 0
    assert "no ground-truth labels" in text
    title = Image.open(out / "topview.png").text["Title"]  # it ended "2D mIoU -"
    assert title.splitlines()[1] == "no ground truth labels, so no 2D mIoU"


def test_demo_rejects_a_bad_size_and_a_missing_scan(tmp_path, capsys) -> None:
    assert fapc_main(["demo", "--size", "big", "--no-progress"]) == 2
    assert "--size" in capsys.readouterr().out
    assert fapc_main(["demo", "--data", str(tmp_path / "nowhere"), "--no-progress"]) == 2
    assert "nowhere" in capsys.readouterr().out


@pytest.mark.parametrize("fps", ["0", "-5", "nan", "inf"])
def test_demo_refuses_an_fps_that_is_not_a_rate(tmp_path, capsys, fps) -> None:
    """--fps 0 or -5 used to stream as fast as the server answers (nan and inf too, with
    every frame 'on schedule'), as if the flag had not been given."""
    assert fapc_main(["demo", "--fps", fps, "--frames", "2", "--size", "80x60", "--out",
                      str(tmp_path / "out"), "--weights", "untrained", "--no-progress"]) == 2
    text = capsys.readouterr().out
    assert text.startswith("fapc demo: fps must be a finite number > 0") and "scan " not in text


@pytest.mark.parametrize("where", ["a file", "/proc/fapc-demo"])
def test_demo_refuses_an_output_folder_it_cannot_write_before_streaming(tmp_path, capsys,
                                                                         where) -> None:
    """The whole scan used to stream first, then the first write raised a traceback."""
    out = tmp_path / "afile" if where == "a file" else Path(where)
    if where == "a file":
        out.write_text("not a folder")
    assert fapc_main(["demo", "--frames", "2", "--size", "80x60", "--out", str(out),
                      "--no-progress"]) == 2
    text = capsys.readouterr().out
    assert text.startswith(f"fapc demo: --out {out}:") and "streaming" not in text
    assert "scan " not in text  # refused before the scan was even rendered


def test_demo_on_a_scannet_export_scores_against_its_label_images(tmp_path, capsys) -> None:
    from fapc.data.synthetic import write_dataset

    scene = write_dataset(tmp_path / "set", scenes=1, frames=4, width=80, height=60, seed=5)[0]
    out = tmp_path / "out"
    assert fapc_main(["demo", "--data", str(scene), "--weights", "untrained", "--no-progress",
                      "--out", str(out)]) == 0
    record = json.loads((out / "demo.json").read_text())
    assert record["processed"] == 4 and record["labelled_frames"] == 4
    assert 0.0 <= record["iou_2d"]["miou"] <= 1.0
    assert record["iou_3d"] is None  # no scene geometry: only the 2D score
    assert len(read_ply(out / "map.ply")) == record["map_points"] > 0
    assert "2D mIoU  0." in capsys.readouterr().out


def test_demo_on_a_sens_file_has_no_score(tmp_path, capsys) -> None:
    from fapc.data.sens import write_sens

    path = tmp_path / "scan.sens"
    write_sens(path, SyntheticScan(seed=6, num_frames=3, width=80, height=60))
    out = tmp_path / "out"
    assert fapc_main(["demo", "--data", str(path), "--weights", "untrained", "--no-progress",
                      "--out", str(out)]) == 0
    record = json.loads((out / "demo.json").read_text())
    assert record["processed"] == 3 and record["iou_2d"] is None
    assert len(read_ply(out / "map.ply")) == record["map_points"] > 0
    assert (out / "topview.png").stat().st_size > 0


def test_demo_scores_scannet_ids_only_through_a_label_map(tmp_path, capsys) -> None:
    """A ScanNet export as ScanNet ships it (label-filt of ScanNet ids, no fapc files):
    no score and the reason without a label map; scored with --label-map."""
    import shutil

    import cv2

    from fapc.data.synthetic import write_dataset

    scene = write_dataset(tmp_path / "set", scenes=1, frames=2, width=80, height=60, seed=9)[0]
    scan = shutil.copytree(scene, tmp_path / "scans" / scene.name)
    (scan / "synthetic.json").unlink()
    (scan / "fapc-labels.json").unlink()
    for png in (scan / "label-filt").iterdir():  # ScanNet id = 100 + NYU40 id
        label = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), np.where(label > 0, label + 100, 0).astype(np.uint16))
    tsv = tmp_path / "labels.tsv"
    tsv.write_text("id\tnyu40id\n" + "".join(f"{100 + n}\t{n}\n" for n in range(1, 41)))
    base = ["demo", "--data", str(scan), "--weights", "untrained", "--no-progress"]
    assert fapc_main([*base, "--out", str(tmp_path / "a")]) == 0
    text = capsys.readouterr().out
    record = json.loads((tmp_path / "a" / "demo.json").read_text())
    assert record["labelled_frames"] == 0 and record["iou_2d"] is None
    assert "labels   no: label-filt/ holds ScanNet category ids" in text
    assert "--label-map" in text
    assert fapc_main([*base, "--label-map", str(tsv), "--out", str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    record = json.loads((tmp_path / "b" / "demo.json").read_text())
    assert record["labelled_frames"] == 2 and record["config"]["label_map"] == str(tsv)
    assert f"labels   yes: ScanNet ids, mapped to NYU40 by {tsv}" in text


def test_a_second_demo_does_not_silently_replace_the_first(tmp_path, monkeypatch,
                                                           capsys) -> None:
    """Every run wrote into ./fapc-demo, the last one's files over the earlier ones'."""
    monkeypatch.chdir(tmp_path)
    tiny = ["demo", "--frames", "2", "--size", "80x60", "--weights", "untrained",
            "--no-progress"]
    assert fapc_main(tiny) == 0 and fapc_main(tiny) == 0
    first, second = (json.loads((tmp_path / name / "demo.json").read_text())
                     for name in ("fapc-demo", "fapc-demo-2"))
    assert first["config"]["out"] == "fapc-demo" and second["config"]["out"] == "fapc-demo-2"
    assert "replacing" not in capsys.readouterr().out
    # a folder named with --out is the one written, and the demo says what it replaces
    assert fapc_main([*tiny, "--out", "fapc-demo"]) == 0
    assert "out      fapc-demo: replacing the demo written there before" in \
        capsys.readouterr().out
    assert not (tmp_path / "fapc-demo-3").exists()


def test_the_picture_title_clears_the_panel_titles_and_the_legend_the_pictures() -> None:
    """A TUM-shaped map (taller than wide per panel) put the two-line title over the
    panel titles."""
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(-2.6, 0.9, 4000), rng.uniform(-1.4, 2.2, 4000),
                           rng.uniform(0, 1, 4000)]).astype(np.float32)
    labels = rng.integers(0, 20, 4000).astype(np.uint8)
    map_data = MapData(xyz, np.zeros((4000, 3), np.uint8), labels, np.ones(4000, np.float32),
                       np.ones(4000, np.int32))
    title = f"tum_rgbd_fr1_xyz ({TUM}), 20 frames 640x480\nno ground truth labels, so no 2D mIoU"
    fig = picture(map_data, None, 0.0, title)
    try:
        fig.canvas.draw()
        top = fig.get_suptitle() and fig._suptitle.get_window_extent()
        legend = fig.legends[0].get_window_extent()
        for ax in fig.axes:
            assert not top.overlaps(ax.title.get_window_extent())
            assert not legend.overlaps(ax.get_tightbbox())
    finally:
        plt.close(fig)


def test_start_up_is_announced_before_it_happens_and_kept_out_of_the_figures(tmp_path, capsys
                                                                              ) -> None:
    """A fresh install's first frame stalled for many seconds with no word (numba kernels
    compiling), and that frame's latency was in the headline FPS and p99."""
    out = tmp_path / "demo"
    assert fapc_main(["demo", *TINY, "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    record = json.loads((out / "demo.json").read_text())
    server = record["server"]
    assert server["warmup_s"] > 0 and server["start_s"] > 0
    assert isinstance(server["kernels_compiled"], int) and server["kernels_compiled"] >= 0
    assert record["results"] == record["processed"] == 5  # the warm-up frames are not here

    def first(prefix: str) -> int:
        return next(i for i, line in enumerate(lines) if line.startswith(prefix))

    announced = first("start-up starting the server, then 2 warm-up frames")
    done = first(f"start-up {server['start_s'] + server['warmup_s']:.1f} s (server ")
    assert announced < done < first("server   ") < first("frames   ")
    assert lines[done].endswith("), not in the figures below")
    assert "numba kernel" in lines[done]
