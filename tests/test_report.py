"""Result tables (Tables II-IV) and figures (Figs. 2, 4, 5, 7) of reloc.report."""

from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

from reloc.common.atomic import atomic_open
from reloc.report import tables
from reloc.report.tables import improvement_table, order_conditions, paper_table

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402

from reloc.report import figures  # noqa: E402
from reloc.scoring import predictions  # noqa: E402


def _row(arch, inp, cond, pos, ori, **extra):
    return {"architecture": arch, "input": inp, "condition": cond,
            "median_position_m": pos, "median_orientation_deg": ori, **extra}


# ----------------------------------------------------------------------------------- tables


def test_paper_table_exact():
    rows = [
        _row("PoseNet", "RGB", "all", 0.554, 5.13, run="a"),
        _row("Dual-stream (stage 3)", "RGB + MND", "all", 0.377, 16.7),
    ]
    assert paper_table(rows) == (
        "| Architecture          | Input     | Median position error | Median orientation error |\n"
        "|:----------------------|:----------|----------------------:|-------------------------:|\n"
        "| PoseNet               | RGB       |                0.55 m |                    5.13° |\n"
        "| Dual-stream (stage 3) | RGB + MND |                0.38 m |                   16.70° |\n"
    )
    titled = paper_table(rows, title="TABLE II: Second Floor")
    assert titled.startswith("**TABLE II: Second Floor**\n\n| Architecture ")
    assert titled.endswith(paper_table(rows))


def test_paper_table_condition_default_and_escaping():
    rows = [{"architecture": "a|b", "input": "RGB\nD",
             "median_position_m": 1, "median_orientation_deg": np.float32(2.5)}]
    text = paper_table(rows)
    assert "| a\\|b " in text and "RGB D" in text and "1.00 m" in text and "2.50°" in text


def test_paper_table_groups_conditions_in_order():
    rows = [
        _row("PoseNet", "RGB", "all", 0.5, 10.0),
        _row("PoseNet", "RGB", "night", 1.24, 29.1),
        _row("PoseNet", "RGB", "corridor", 0.7, 7.0),
        _row("PoseNet", "RGB", "normal", 0.36, 6.08),
        _row("Dual-stream", "RGB-MND", "normal", 0.26, 4.32),
        _row("PoseNet", "RGB", "fast", 0.52, 13.03),
        _row("PoseNet", "RGB", "dynamic", 0.44, 9.82),
    ]
    lines = paper_table(rows).splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == [
        "Architecture", "Input",
        "Normal: position", "Normal: orientation",
        "Fast movement: position", "Fast movement: orientation",
        "Dynamic: position", "Dynamic: orientation",
        "Night-time: position", "Night-time: orientation",
        "corridor: position", "corridor: orientation",
        "All: position", "All: orientation",
    ]  # fmt: skip
    assert len(lines) == 4  # header, separator, one line per (architecture, input)
    posenet = [c.strip() for c in lines[2].strip("|").split("|")]
    assert posenet == ["PoseNet", "RGB", "0.36 m", "6.08°", "0.52 m", "13.03°", "0.44 m", "9.82°",
                       "1.24 m", "29.10°", "0.70 m", "7.00°", "0.50 m", "10.00°"]
    dual = [c.strip() for c in lines[3].strip("|").split("|")]
    assert dual == ["Dual-stream", "RGB-MND", "0.26 m", "4.32°"] + ["—"] * 10
    assert order_conditions(["all", "b", "Night", "a", "normal", "b"]) == ["normal", "Night", "b", "a", "all"]


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"input": "RGB", "median_position_m": 1.0, "median_orientation_deg": 1.0},
         r"row 1: missing key 'architecture'"),
        ({"architecture": "X", "input": "RGB", "median_orientation_deg": 1.0},
         r"row 1 \(X, RGB\): missing key 'median_position_m'"),
        (_row("X", "RGB", "all", float("nan"), 1.0), r"row 1 \(X, RGB\): 'median_position_m' is not finite"),
        (_row("X", "RGB", "all", 1.0, float("inf")), r"'median_orientation_deg' is not finite"),
        (_row("X", "RGB", "all", "0.3", 1.0), r"'median_position_m' must be a number"),
        (_row("X", "RGB", "all", -0.1, 1.0), r"negative"),
        (_row("PoseNet", "RGB", "all", 0.2, 1.0), r"row 1 \(PoseNet, RGB\): a second row for condition 'all'"),
        ("not a dict", r"row 1: expected a dict"),
    ],
)
def test_paper_table_bad_rows(bad, match):
    with pytest.raises(ValueError, match=match):
        paper_table([_row("PoseNet", "RGB", "all", 0.5, 5.0), bad])


def test_paper_table_empty():
    with pytest.raises(ValueError):
        paper_table([])


def test_improvement_table():
    posenet = {"night": {"median_position_m": 1.24, "median_orientation_deg": 29.10},
               "normal": {"median_position_m": 0.36, "median_orientation_deg": 6.08},
               "dynamic": {"median_position_m": 0.40, "median_orientation_deg": 0.0}}
    dual = {"normal": {"median_position_m": 0.26, "median_orientation_deg": 4.32},
            "night": {"median_position_m": 0.39, "median_orientation_deg": 7.48},
            "dynamic": {"median_position_m": 0.50, "median_orientation_deg": 1.0},
            "fast": {"median_position_m": 0.31, "median_orientation_deg": 9.00}}
    lines = improvement_table(posenet, dual, "PoseNet", "Dual-stream").splitlines()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    assert cells[0] == ["Condition", "PoseNet position", "Dual-stream position", "Position improvement",
                        "PoseNet orientation", "Dual-stream orientation", "Orientation improvement"]
    body = {c[0]: c[1:] for c in cells[2:]}
    assert list(body) == ["Normal", "Fast movement", "Dynamic", "Night-time"]
    # 100 (0.36 - 0.26) / 0.36 = 27.78; 100 (6.08 - 4.32) / 6.08 = 28.95
    assert body["Normal"] == ["0.36 m", "0.26 m", "+27.8%", "6.08°", "4.32°", "+28.9%"]
    # 100 (1.24 - 0.39) / 1.24 = 68.55; 100 (29.10 - 7.48) / 29.10 = 74.30
    assert body["Night-time"] == ["1.24 m", "0.39 m", "+68.5%", "29.10°", "7.48°", "+74.3%"]
    # worse model: 100 (0.40 - 0.50) / 0.40 = -25.0; zero baseline: undefined
    assert body["Dynamic"] == ["0.40 m", "0.50 m", "-25.0%", "0.00°", "1.00°", "—"]
    assert body["Fast movement"] == ["—", "0.31 m", "—", "—", "9.00°", "—"]


def test_improvement_table_bad():
    good = {"normal": {"median_position_m": 0.3, "median_orientation_deg": 5.0}}
    msg = r"baseline 'PoseNet', condition 'normal': missing key 'median_orientation_deg'"
    with pytest.raises(ValueError, match=msg):
        improvement_table({"normal": {"median_position_m": 0.3}}, good, "PoseNet", "Dual")
    with pytest.raises(ValueError, match=r"model 'Dual', condition 'normal': 'median_position_m' is not finite"):
        improvement_table(good, {"normal": {"median_position_m": math.nan, "median_orientation_deg": 1.0}},
                          "PoseNet", "Dual")
    with pytest.raises(ValueError):
        improvement_table({}, {}, "a", "b")


def test_write_table(tmp_path):
    out = tables.write_table("| a |\n", tmp_path / "sub" / "t.md")
    assert out.read_text(encoding="utf-8") == "| a |\n"
    assert os.listdir(out.parent) == ["t.md"]


# ----------------------------------------------------------------------------------- figures


def _assert_png(path):
    assert path.is_file() and path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100
    assert os.listdir(path.parent) == [path.name]  # no temporary file left behind


def test_cumulative_curve():
    x, y = figures.cumulative_curve([3, 1, 2])
    np.testing.assert_array_equal(x, [1, 2, 3])
    np.testing.assert_allclose(y, [1 / 3, 2 / 3, 1])
    x, y = figures.cumulative_curve(np.array([0.5, 0.5]))
    np.testing.assert_allclose(y, [0.5, 1.0])
    for bad in ([], [1.0, np.nan], [[1.0, 2.0]], [-1.0]):
        with pytest.raises(ValueError):
            figures.cumulative_curve(bad)


def test_cumulative_histogram(tmp_path):
    rng = np.random.default_rng(0)
    runs = {
        "PoseNet": {"position_error_m": rng.gamma(2, 0.3, 200), "orientation_error_deg": rng.gamma(2, 3, 200)},
        "Dual-stream": {"position_error_m": rng.gamma(2, 0.2, 50), "orientation_error_deg": rng.gamma(2, 2, 50)},
    }
    out = figures.cumulative_histogram(runs, tmp_path / "fig5" / "cum.png", title="Fig. 5")
    assert out == tmp_path / "fig5" / "cum.png"
    _assert_png(out)


@pytest.mark.parametrize(
    "runs, match",
    [
        ({}, "non-empty"),
        ({"a": {"position_error_m": np.ones(3)}}, "missing key 'orientation_error_deg'"),
        ({"a": {"position_error_m": np.array([]), "orientation_error_deg": np.array([])}}, "empty"),
        ({"a": {"position_error_m": np.ones(3), "orientation_error_deg": np.ones(4)}}, "3 position errors but 4"),
        ({"a": {"position_error_m": np.ones(3), "orientation_error_deg": np.array([1, np.nan, 2])}}, "non-finite"),
    ],
)
def test_cumulative_histogram_bad(tmp_path, runs, match):
    with pytest.raises(ValueError, match=match):
        figures.cumulative_histogram(runs, tmp_path / "cum.png")
    assert not any(tmp_path.iterdir())


def test_choose_up_axis():
    t = np.linspace(0, 2 * np.pi, 100)
    # 7-Scenes-like: walking in x-z, height (y) nearly constant
    xyz = np.stack([2 * np.cos(t), 1.5 + 0.05 * np.sin(3 * t), 1.5 * np.sin(t)], 1)
    assert figures.choose_up_axis(xyz) == 1
    assert figures.choose_up_axis(xyz[:, [0, 2, 1]], "auto") == 2
    assert figures.choose_up_axis(xyz, "x") == 0 and figures.choose_up_axis(xyz, 2) == 2
    for bad in ("w", 3, -1, True, "xy"):
        with pytest.raises(ValueError):
            figures.choose_up_axis(xyz, bad)


def test_trajectory_plot(tmp_path):
    rng = np.random.default_rng(1)
    t = np.linspace(0, 2 * np.pi, 120)
    gt = np.stack([2 * np.cos(t), 1.5 + 0.02 * t, np.sin(t)], 1)
    pred = gt + rng.normal(0, 0.1, gt.shape)
    train = gt * 1.1
    out = figures.trajectory_plot(gt, pred, tmp_path / "a" / "traj.png", train_xyz=train, title="Fig. 4")
    _assert_png(out)
    out = figures.trajectory_plot(gt, pred, tmp_path / "b" / "traj.png", up_axis="z", error_lines=True,
                                  sequence=np.repeat(["seq-01", "seq-02"], 60))
    _assert_png(out)


def test_trajectory_plot_bad(tmp_path):
    gt = np.zeros((5, 3))
    gt[:, 0] = np.arange(5)
    with pytest.raises(ValueError, match="5 positions but pred_xyz has 4"):
        figures.trajectory_plot(gt, gt[:4], tmp_path / "t.png")
    with pytest.raises(ValueError, match=r"gt_xyz: expected shape \(N, 3\)"):
        figures.trajectory_plot(gt[:, :2], gt[:, :2], tmp_path / "t.png")
    with pytest.raises(ValueError, match="train_xyz: empty"):
        figures.trajectory_plot(gt, gt, tmp_path / "t.png", train_xyz=np.zeros((0, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        figures.trajectory_plot(gt, gt + np.nan, tmp_path / "t.png")
    with pytest.raises(ValueError, match="up_axis"):
        figures.trajectory_plot(gt, gt, tmp_path / "t.png", up_axis="up")
    with pytest.raises(ValueError, match="sequence labels"):
        figures.trajectory_plot(gt, gt, tmp_path / "t.png", sequence=[1, 2])
    assert not any(tmp_path.iterdir())


def test_activation_bars(tmp_path):
    stats = {"night": {"colour (concat)": 0.08, "depth (concat)": 0.04, "fused": 0.04},
             "normal": {"colour (concat)": 0.20, "depth (concat)": 0.10, "fused": 0.15, "extra": 0.3}}
    out = figures.activation_bars(stats, tmp_path / "fig2.png", title="Fig. 2")
    _assert_png(out)
    for bad in ({}, {"normal": {}}, {"normal": {"fused": float("nan")}}, {"normal": {"fused": "0.1"}}):
        with pytest.raises(ValueError):
            figures.activation_bars(bad, tmp_path / "bad.png")
    assert os.listdir(tmp_path) == ["fig2.png"]


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    target = tmp_path / "x.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["x.txt"]
    with atomic_open(target, "w") as f:
        f.write("new")
    assert target.read_text() == "new" and os.listdir(tmp_path) == ["x.txt"]


# ----------------------------------------------------------------------------------- predictions.csv


def _write_predictions(path, columns, rows):
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        w.writerows(rows)


def _prediction_row(i, cond):
    gt = [i, 2 * i, 0.5, 1, 0, 0, 0]
    pred = [i + 0.1, 2 * i, 0.5, 0.9, 0.1, 0, 0]
    return [f"seq-01/frame-{i:06d}.color.png", "seq-01", cond, *gt, *pred, 0.1 * (i + 1), 2.0 * i]


def test_load_predictions(tmp_path):
    path = tmp_path / "predictions.csv"
    cols = [*predictions.PREDICTION_COLUMNS, "position_std_m"]
    rows = [_prediction_row(0, "normal") + [0.05], _prediction_row(1, "night") + [""],
            _prediction_row(2, "night") + [0.2]]
    _write_predictions(path, cols, rows)
    p = predictions.load_predictions(path)
    assert p["condition"].tolist() == ["normal", "night", "night"]
    assert p["path"][1] == "seq-01/frame-000001.color.png" and p["sequence"].dtype.kind == "U"
    assert p["position_error_m"].dtype == np.float64
    np.testing.assert_allclose(p["position_error_m"], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(p["orientation_error_deg"], [0, 2, 4])
    np.testing.assert_allclose(p["gt_xyz"], [[0, 0, 0.5], [1, 2, 0.5], [2, 4, 0.5]])
    np.testing.assert_allclose(p["pred_xyz"][:, 0], [0.1, 1.1, 2.1])
    np.testing.assert_allclose(p["pred_quat"][0], [0.9, 0.1, 0, 0])
    assert p["gt_quat"].shape == (3, 4)
    assert p["position_std_m"][0] == 0.05 and np.isnan(p["position_std_m"][1])
    # the arrays feed the figures directly
    night = p["condition"] == "night"
    run = {"position_error_m": p["position_error_m"][night], "orientation_error_deg": p["orientation_error_deg"][night]}
    figures.cumulative_histogram({"night": run}, tmp_path / "figs" / "cum.png")
    _assert_png(tmp_path / "figs" / "cum.png")


def test_load_predictions_errors(tmp_path):
    path = tmp_path / "predictions.csv"
    cols = [c for c in predictions.PREDICTION_COLUMNS if c != "pred_qz"]
    _write_predictions(path, cols, [])
    with pytest.raises(ValueError, match=r"predictions\.csv: missing column\(s\) 'pred_qz'"):
        predictions.load_predictions(path)
    path.write_text("")
    with pytest.raises(ValueError, match=r"predictions\.csv: empty file"):
        predictions.load_predictions(path)
    bad = _prediction_row(0, "normal")
    bad[3] = "abc"
    _write_predictions(path, predictions.PREDICTION_COLUMNS, [_prediction_row(1, "normal"), bad])
    with pytest.raises(ValueError, match=r"predictions\.csv, line 3: column 'gt_x' has a non-numeric value 'abc'"):
        predictions.load_predictions(path)
    _write_predictions(path, predictions.PREDICTION_COLUMNS, [_prediction_row(1, "normal")[:-1]])
    with pytest.raises(ValueError, match=r"line 2: 18 fields but 19 columns"):
        predictions.load_predictions(path)
    _write_predictions(path, predictions.PREDICTION_COLUMNS, [])
    p = predictions.load_predictions(path)
    assert p["gt_xyz"].shape == (0, 3) and p["position_error_m"].shape == (0,)
