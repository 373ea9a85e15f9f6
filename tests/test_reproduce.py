"""reloc.reproduce: the paper's Tables I-IV trained end to end on tiny fake 7-Scenes scenes (tiny network, few steps).

Table IV is trained once (module fixture); the other tests copy its experiment folders (mtimes kept) so reuse,
refusal and retraining are checked against real checkpoints without training them again.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fakedata import write_seven_scenes
from reloc.experiment import reproduce as xr
from reloc.experiment import provenance
from reloc.report import paper_tables as rp
from reloc.experiment.checkpoints import read_checkpoint
from reloc.common.paths import CONF_DIR
from reloc.report.tables import scene_table
from reloc.experiment.stages.base import model_inputs

# a few optimiser steps of a tiny network: every stage trains and evaluates for real, in seconds
TINY = [
    "experiment=smoke",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
    *(f"stages.{s}.{k}=2" for s in ("separate", "finetune_fc", "finetune_all", "single") for k in ("max_steps", "val_every")),
    "model.fusion_dim=256",  # >= the concatenated features (fusion_init=color starts it as the colour head)
    "model.feat_dim=128",
    "model.aux_fc_dim=64",
]


def run_reproduce(overrides: list[str]) -> dict:
    """What ``python -m reloc.reproduce <overrides>`` does (composed inside the config search path, as the app)."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("reproduce", overrides=overrides)
        return rp.reproduce(cfg, overrides)


def compose_reproduce(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("reproduce", overrides=overrides)


def plan(over: list[str]):
    """``(table spec, run plans)`` of ``python -m reloc.reproduce <over>``."""
    cfg = compose_reproduce(over)
    spec = rp.table_spec(cfg)
    return spec, xr.plan_runs(cfg, over, spec)


def scene_overrides(root: Path) -> list[str]:
    return ["data=sevenscenes", f"data.root={root}"]


def write_scene(root: Path, scene: str = "chess", night: bool = True) -> Path:
    seqs = {"seq-01": 8, "seq-02": 4, "seq-03": 4} if night else {"seq-01": 8, "seq-02": 4}
    return write_seven_scenes(root, sequences=seqs, train=(1,), test=(2, 3) if night else (2,), size=(64, 48),
                              conditions={"seq-03": "night"} if night else None, scene=scene, seed=scene)


def metrics(out: Path, run: str, stage: str) -> dict:
    return json.loads((out / "runs" / run / stage / "metrics.json").read_text())


def finals(out: Path) -> dict[str, float]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in sorted(out.glob("runs/**/final.ckpt"))}


def table_lines(md: str, first_cell: str) -> list[list[str]]:
    """The cells of every Markdown table line of ``md`` whose first cell is ``first_cell``."""
    out = []
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if cells[0] == first_cell:
                out.append(cells)
    return out


def fmt(entry: dict) -> list[str]:
    m = entry["median_position_m"]  # below 0.1 m (refined poses) to the millimetre
    return [f"{m:.3f} m" if m < 0.1 else f"{m:.2f} m", f"{entry['median_orientation_deg']:.2f}°"]


@pytest.fixture(scope="module")
def table4(module_dir):
    """Table IV trained once on a fake scene whose test split has a normal and a night sequence."""
    base = module_dir
    scene = write_scene(base / "data")
    out = base / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(base / "cache"))
        over = [*TINY, *scene_overrides(scene), f"paths.output_root={out}"]
        payload = run_reproduce(["table=table4", *over])
    return {"out": out, "scene": scene, "payload": payload}


def copy_runs(table4: dict, dest: Path) -> Path:
    """The fixture's experiment folders under another output root (file times kept)."""
    shutil.copytree(table4["out"] / "runs", dest / "runs", copy_function=shutil.copy2)
    return dest


def base_overrides(table4: dict, out: Path) -> list[str]:
    return [*TINY, *scene_overrides(table4["scene"]), f"paths.output_root={out}"]


# ------------------------------------------------------------------------------ Table IV end to end


def test_table4_numbers_come_from_the_runs(table4):
    out = table4["out"]
    posenet = metrics(out, "posenet_rgb", "single")["test"]["pose"]
    dual = metrics(out, "dual_stream", "finetune_all")["test"]["fused"]
    assert set(posenet) == {"all", "normal", "night"}  # the fake data has no fast/dynamic sequences

    md = (out / "tables" / "table4" / "table.md").read_text()
    assert md.startswith("# Table IV")
    assert "Normal: position" in md and "Night-time: orientation" in md and "Fast movement" not in md
    assert "test frames: Normal 4, Night-time 4" in md
    (pose_line,) = table_lines(md, "PoseNet")
    (dual_line,) = table_lines(md, "Dual-stream CNN")
    assert pose_line[1:] == ["RGB", *fmt(posenet["normal"]), *fmt(posenet["night"])]
    assert dual_line[1:] == ["RGB-MND depth (3+3)", *fmt(dual["normal"]), *fmt(dual["night"])]
    for label, run, stage, head in (("PoseNet", "posenet_rgb", "single", "pose"),
                                    ("Dual-stream CNN", "dual_stream", "finetune_all", "fused")):
        refined = metrics(out, run, stage)["test"][f"{head}/refined"]  # the same stage's refined entry
        (line,) = table_lines(md, f"{label}, refined against the map")
        assert line[2:] == [*fmt(refined["normal"]), *fmt(refined["night"])]

    # the improvement in percent, recomputed from the runs' unrounded medians
    payload = json.loads((out / "tables" / "table4" / "table.json").read_text())
    for cond, label in (("normal", "Normal"), ("night", "Night-time")):
        b, m = posenet[cond], dual[cond]
        pos = 100 * (b["median_position_m"] - m["median_position_m"]) / b["median_position_m"]
        ori = 100 * (b["median_orientation_deg"] - m["median_orientation_deg"]) / b["median_orientation_deg"]
        (line,) = table_lines(md, label)
        assert line == [label, *fmt(b)[:1], *fmt(m)[:1], f"{pos:+.1f}%", *fmt(b)[1:], *fmt(m)[1:], f"{ori:+.1f}%"]
        assert payload["improvement"]["percent"][cond]["position"] == pytest.approx(pos, rel=1e-12)
        assert payload["improvement"]["percent"][cond]["orientation"] == pytest.approx(ori, rel=1e-12)

    rows = {r["id"]: r for r in payload["rows"]}
    assert rows["posenet"]["results"] == {c: posenet[c] for c in ("normal", "night")}
    assert rows["dual_stream"]["results"] == {c: dual[c] for c in ("normal", "night")}
    assert rows["dual_stream"]["checkpoint"] == str(out / "runs" / "dual_stream" / "finetune_all" / "final.ckpt")
    assert rows["posenet"]["trained_now"] and rows["dual_stream"]["trained_now"]
    assert payload == table4["payload"]
    for name in ("cumulative.png", "cumulative-normal.png", "cumulative-night.png"):
        assert (out / "tables" / "table4" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # each run trained exactly as `python -m reloc.train <overrides> name=runs/<key>` would
    cfg = OmegaConf.load(out / "runs" / "posenet_rgb" / "single" / "config.yaml")
    assert cfg.name == "runs/posenet_rgb" and cfg.model.input == "rgb" and cfg.stages.single.max_steps == 2


def test_curves_are_the_table_frames(table4):
    """cumulative.png plots the table's frames: the median of each curve is the table's median."""
    spec = rp.table_spec(compose_reproduce(["table=table4"]))
    rows = table4["payload"]["rows"]
    for cond in ("normal", "night"):
        curves = rp._curves(rows, spec, [cond])
        for row, (name, c) in zip(rows, curves.items()):
            assert name == f"{row['architecture']} ({row['input']})"
            assert np.median(c["position_error_m"]) == pytest.approx(row["results"][cond]["median_position_m"])
            assert np.median(c["orientation_error_deg"]) == pytest.approx(row["results"][cond]["median_orientation_deg"])


# ------------------------------------------------------------------------------ reuse, refusal, retraining


def test_second_invocation_reuses_the_checkpoints(table4, tmp_path, monkeypatch, caplog):
    out = copy_runs(table4, tmp_path / "out")  # another output root: paths are not part of the comparison
    before = finals(out)
    assert len(before) == 4
    # a reused stage without its predictions file is evaluated again, not retrained
    (out / "runs" / "posenet_rgb" / "single" / "eval-test" / "predictions-pose.csv").unlink()

    def no_training(*args, **kwargs):
        raise AssertionError("a matching run was trained again")

    monkeypatch.setattr(xr.Runner, "run_stage", no_training)
    t0 = time.perf_counter()
    with caplog.at_level(logging.INFO, logger="reloc.reproduce"):
        payload = run_reproduce(["table=table4", *base_overrides(table4, out)])
    assert time.perf_counter() - t0 < 45
    assert finals(out) == before
    assert "stage finetune_all reused" in caplog.text and "has no test results: evaluating" in caplog.text
    assert (out / "runs" / "posenet_rgb" / "single" / "eval-test" / "predictions-pose.csv").is_file()
    old = {r["id"]: r for r in table4["payload"]["rows"]}
    for row in payload["rows"]:
        assert not row["trained_now"]
        for cond, entry in row["results"].items():
            for key in ("median_position_m", "median_orientation_deg"):
                assert entry[key] == pytest.approx(old[row["id"]]["results"][cond][key], rel=1e-6)


def test_changed_override_refuses_then_retrain_retrains_only_that_run(table4, tmp_path, caplog):
    out = copy_runs(table4, tmp_path / "out")
    before = finals(out)
    over = ["table=table4", *base_overrides(table4, out), "stages.single.max_steps=3"]
    with pytest.raises(rp.ReproduceError, match=r"stages\.single\.max_steps: trained with 2, now 3(.|\n)*retrain=true"):
        run_reproduce(over)
    assert finals(out) == before  # nothing was touched

    with caplog.at_level(logging.INFO, logger="reloc.reproduce"):
        payload = run_reproduce([*over, "retrain=true"])
    assert "stages.single.max_steps: trained with 2, now 3" in caplog.text
    after = finals(out)
    posenet = os.path.join("runs", "posenet_rgb", "single", "final.ckpt")
    assert after[posenet] != before[posenet]
    assert {k: v for k, v in after.items() if k != posenet} == {k: v for k, v in before.items() if k != posenet}
    assert metrics(out, "posenet_rgb", "single")["steps"] == 3
    rows = {r["id"]: r for r in payload["rows"]}
    assert rows["posenet"]["trained_now"] and not rows["dual_stream"]["trained_now"]
    assert rows["posenet"]["results"]["normal"] == metrics(out, "posenet_rgb", "single")["test"]["pose"]["normal"]


def test_table1_reuses_posenet_rgb_and_trains_a_depth_encoding(table4, tmp_path):
    out = copy_runs(table4, tmp_path / "out")
    before = finals(out)
    drop = [f"~table.rows.{r}{x}" for r in ("single", "triple", "normals", "mnd") for x in ("", "_refined")]
    payload = run_reproduce(["table=table1", *drop, *base_overrides(table4, out)])
    assert finals(out)[os.path.join("runs", "posenet_rgb", "single", "final.ckpt")] == before[
        os.path.join("runs", "posenet_rgb", "single", "final.ckpt")]
    meta = read_checkpoint(out / "runs" / "posenet_depth_jet" / "single" / "final.ckpt")["reloc"]
    assert meta["inputs"] == {"encoding": "jet", "in_channels": 3}
    md = (out / "tables" / "table1" / "table.md").read_text()
    assert table_lines(md, "Architecture") == [["Architecture", "Input", "Median position error", "Median orientation error"]]
    rgb = metrics(out, "posenet_rgb", "single")["test"]["pose"]["normal"]
    jet = metrics(out, "posenet_depth_jet", "single")["test"]["pose"]["normal"]
    assert table_lines(md, "PoseNet") == [["PoseNet", "RGB", *fmt(rgb)], ["PoseNet", "Colorized depth", *fmt(jet)]]
    # each network row followed by its poses refined against the run's map, from the same metrics.json
    rgb_r = metrics(out, "posenet_rgb", "single")["test"]["pose/refined"]["normal"]
    jet_r = metrics(out, "posenet_depth_jet", "single")["test"]["pose/refined"]["normal"]
    refined = "PoseNet, refined against the map"
    assert table_lines(md, refined) == [[refined, "RGB", *fmt(rgb_r)], [refined, "Colorized depth", *fmt(jet_r)]]
    assert [r["id"] for r in payload["rows"]] == ["rgb", "rgb_refined", "jet", "jet_refined"]
    assert [r["trained_now"] for r in payload["rows"]] == [False, False, True, True]


# ------------------------------------------------------------------------------ Table III


def test_table3_needs_the_sevenscenes_root(tmp_path):
    over = ["table=table3", *TINY, f"paths.output_root={tmp_path / 'out'}"]
    with pytest.raises(rp.ReproduceError, match="sevenscenes_root=/path/to/7scenes"):
        run_reproduce(over)
    root = tmp_path / "7scenes"
    write_scene(root, "chess", night=False)
    with pytest.raises(rp.ReproduceError, match=r"missing scene folder\(s\) fire, heads, office, pumpkin, redkitchen, stairs"):
        run_reproduce([*over, f"sevenscenes_root={root}"])
    assert not (tmp_path / "out" / "runs").exists()  # nothing trained


def test_table3_has_the_papers_eight_columns():
    spec = rp.table_spec(compose_reproduce(["table=table3"]))
    assert [r.label for r in spec.rows] == [
        "PoseNet (RGB-D)", "PoseNet (RGB+MND)", "PoseNet (RGB)", "PoseNet (MND)", "Dual-stream (RGB-MND)",
        "Bayesian PoseNet (RGB)", "Bayesian PoseNet (MND)", "Bayesian Dual-stream (RGB-MND)"]
    assert [r.bayesian for r in spec.rows] == [0] * 5 + [30] * 3
    # a Bayesian column evaluates the checkpoint of its deterministic column: no run of its own
    assert sorted({r.run for r in spec.rows}) == ["dual_stream", "posenet_depth_mnd", "posenet_rgb", "posenet_rgb_mnd",
                                            "posenet_rgbd_single"]


def test_bayesian_table_reuses_table4_runs():
    spec, plans = plan(["table=bayesian"])
    assert [(r.label, r.bayesian) for r in spec.rows] == [
        ("PoseNet (RGB)", 0), ("Bayesian PoseNet (RGB)", 30), ("Dual-stream CNN (RGB-MND depth (3+3))", 0),
        ("Bayesian dual-stream CNN (RGB-MND depth (3+3))", 30)]
    assert spec.improvement == ("bayes_posenet", "bayes_dual_stream")
    _, table4 = plan(["table=table4"])
    assert {p.key: p.exp_dir for p in plans} == {p.key: p.exp_dir for p in table4}


#: Table III down to PoseNet RGB and Bayesian PoseNet RGB with 3 samples, on two scenes
TABLE3_SMALL = ["table.scenes=[chess,fire]", "table.improvement=null", "table.rows.bayes_posenet_rgb.bayesian=3",
                *(f"~table.rows.{r}" for r in ("posenet_rgbd", "posenet_rgb_mnd", "posenet_mnd", "dual_stream",
                                                "bayes_posenet_mnd", "bayes_dual_stream"))]


def test_table3_on_two_scenes(tmp_path, caplog):
    from reloc.scoring.run import evaluate

    root = tmp_path / "7scenes"
    for s in ("chess", "fire"):
        write_scene(root, s, night=False)
    out = tmp_path / "out"
    over = ["table=table3", *TINY, f"paths.output_root={out}", f"sevenscenes_root={root}", *TABLE3_SMALL]
    payload = run_reproduce(over)
    md = (out / "tables" / "table3" / "table.md").read_text()
    per, bayes = {}, {}
    for s in ("chess", "fire"):
        stage = out / "runs" / f"7scenes-{s}" / "posenet_rgb" / "single"
        cfg = OmegaConf.load(stage / "config.yaml")
        assert cfg.data.source == "7scenes" and cfg.data.root == str(root / s)
        per[s] = metrics(out, f"7scenes-{s}/posenet_rgb", "single")["test"]["pose"]["all"]
        # the Bayesian column: reloc.evaluate's Bayesian sampling of the same checkpoint, same seed, same numbers
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            ev = compose("evaluate", overrides=[*TINY, *scene_overrides(root / s), "model=posenet_rgb",
                                                f"ckpt_path={stage / 'final.ckpt'}", "bayesian.samples=3",
                                                f"out_dir={tmp_path / 'eval' / s}", "report=false"])
        bayes[s] = evaluate(ev)["heads"]["pose"]["all"]
        written = json.loads((stage / "eval-test-bayes3" / "metrics.json").read_text())
        assert written["samples"] == 3 and written["heads"]["pose"]["all"] == bayes[s]
        assert bayes[s] != per[s]
        (line,) = table_lines(md, s.capitalize())
        assert line == [s.capitalize(), ", ".join(fmt(per[s])), ", ".join(fmt(bayes[s]))]
    assert "Bayesian PoseNet (RGB)" in md and "Bayesian: 3 samples per frame" in md
    mean = {k: (per["chess"][k] + per["fire"][k]) / 2 for k in ("median_position_m", "median_orientation_deg")}
    bmean = {k: (bayes["chess"][k] + bayes["fire"][k]) / 2 for k in ("median_position_m", "median_orientation_deg")}
    assert table_lines(md, "Average") == [["Average", ", ".join(fmt(mean)), ", ".join(fmt(bmean))]]
    assert payload["average"]["posenet_rgb"] == pytest.approx(mean)
    assert payload["average"]["bayes_posenet_rgb"] == pytest.approx(bmean)
    assert [(r["scene"], r["id"], r["bayesian_samples"]) for r in payload["rows"]] == [
        ("chess", "posenet_rgb", 0), ("chess", "bayes_posenet_rgb", 3),
        ("fire", "posenet_rgb", 0), ("fire", "bayes_posenet_rgb", 3)]
    assert (out / "tables" / "table3" / "cumulative.png").is_file()

    # a second invocation reuses the trained runs and the Bayesian evaluations
    with caplog.at_level(logging.INFO, logger="reloc.reproduce"):
        again = run_reproduce(over)
    assert caplog.text.count("reusing the Bayesian evaluation") == 2
    assert again["average"] == payload["average"]


def test_scene_table_layout():
    cells = {"chess": {"A (x)": {"median_position_m": 0.5, "median_orientation_deg": 10.0}},
             "fire": {"A (x)": {"median_position_m": 0.25, "median_orientation_deg": 4.0}}}
    md = scene_table(cells, ["A (x)", "B (y)"])
    assert table_lines(md, "Average") == [["Average", "0.38 m, 7.00°", "—"]]
    assert table_lines(md, "Chess") == [["Chess", "0.50 m, 10.00°", "—"]]
    with pytest.raises(ValueError, match="scene 'fire', column 'A \\(x\\)'"):
        scene_table({"fire": {"A (x)": {"median_position_m": -1, "median_orientation_deg": 1}}}, ["A (x)"])


# ------------------------------------------------------------------------------ composing the runs


def test_tables_1_and_2_compose_the_right_models():
    spec, plans = plan(["table=table1"])
    inputs = {p.key: model_inputs(OmegaConf.to_container(p.cfg.model, resolve=True),
                                  OmegaConf.to_container(p.cfg.encoding, resolve=True)) for p in plans}
    assert inputs == {
        "posenet_rgb": {"encoding": None, "in_channels": 3},
        "posenet_depth_single": {"encoding": "single", "in_channels": 1},
        "posenet_depth_triple": {"encoding": "triple", "in_channels": 3},
        "posenet_depth_normals": {"encoding": "normals", "in_channels": 3},
        "posenet_depth_jet": {"encoding": "jet", "in_channels": 3},
        "posenet_depth_mnd": {"encoding": "mnd", "in_channels": 3},
    }
    assert all(p.stages == ["single"] for p in plans)
    inputs = ["RGB", "Single depth", "Triple-depth", "Normalized depth", "Colorized depth", "MND"]
    assert [r.input for r in spec.rows] == [i for i in inputs for _ in range(2)]  # network, then refined
    assert [r.head for r in spec.rows] == ["pose", "pose/refined"] * 6

    spec, plans = plan(["table=table2"])
    by_key = {p.key: p for p in plans}
    assert model_inputs(dict(by_key["posenet_rgbd_single"].cfg.model), dict(by_key["posenet_rgbd_single"].cfg.encoding)) \
        == {"encoding": "single", "in_channels": 4}
    assert model_inputs(dict(by_key["posenet_rgb_mnd"].cfg.model), dict(by_key["posenet_rgb_mnd"].cfg.encoding)) \
        == {"encoding": "mnd", "in_channels": 6}
    assert by_key["dual_stream"].cfg.model.name == "dual_stream" and by_key["dual_stream"].cfg.encoding.method == "mnd"
    assert by_key["dual_stream"].stages == ["separate", "finetune_fc", "finetune_all"]
    assert [(r.run, r.stage, r.head) for r in spec.rows][-4:] == [
        ("dual_stream", "finetune_fc", "fused"), ("dual_stream", "finetune_fc", "fused/refined"),
        ("dual_stream", "finetune_all", "fused"), ("dual_stream", "finetune_all", "fused/refined")]
    # a table that needs only stage one of the dual-stream run trains only stage one
    over = ["table=table4", "table.rows.dual_stream.stage=separate", "table.rows.dual_stream.head=depth",
            "~table.rows.dual_stream_refined"]
    _, plans = plan(over)
    assert {p.key: p.stages for p in plans} == {"posenet_rgb": ["single"], "dual_stream": ["separate"]}


def test_runs_compose_exactly_like_the_plain_training_command():
    """The lead's `python -m reloc.train model=posenet_rgb name=runs/posenet_rgb` (and `name=runs/dual_stream`)
    resolve to the very config reloc.reproduce composes for those runs, so their stages are reused."""
    _, plans = plan(["table=table4"])
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        plain = {"posenet_rgb": compose("train", overrides=["model=posenet_rgb", "name=runs/posenet_rgb"]),
                 "dual_stream": compose("train", overrides=["name=runs/dual_stream"])}
    for p in plans:
        assert OmegaConf.to_container(p.cfg, resolve=True) == OmegaConf.to_container(plain[p.key], resolve=True)
    assert [p.exp_dir for p in plans] == [Path("outputs/runs/posenet_rgb").resolve(), Path("outputs/runs/dual_stream").resolve()]


def test_weight_config_compares_what_changes_the_weights():
    def cfg(*over):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("train", overrides=list(over))

    def diff(a, b, stage, defaults=None):
        return provenance.config_differences(provenance.weight_config(a, stage), provenance.weight_config(b, stage), defaults)

    rgb = cfg("model=posenet_rgb")
    # outputs, dashboards, progress bars, loader workers and other stages' budgets do not change the weights
    same = cfg("model=posenet_rgb", "paths.output_root=/elsewhere", "name=x", "logger=many", "data.num_workers=2",
               "trainer.enable_progress_bar=false", "evaluate_at_end=false", "stages.separate.max_steps=1",
               "encoding=jet")  # an RGB PoseNet reads no depth
    assert diff(rgb, same, "single") == []
    assert diff(rgb, cfg("model=posenet_rgb", "optimizer.lr=0.01"), "single") == [
        "optimizer.lr: trained with 0.001, now 0.01"]
    dual = cfg()
    assert diff(dual, cfg("stages.single.max_steps=1", "stages.finetune_all.max_steps=1"), "finetune_fc") == []
    assert diff(dual, cfg("stages.separate.max_steps=1"), "finetune_all") == [
        "stages.separate.max_steps: trained with 200, now 1"]
    assert diff(dual, cfg("encoding=jet"), "separate") == ["encoding.method: trained with 'mnd', now 'jet'"]
    # a key the recorded config lacks: accepted at its default (an option added later), not when set by an override
    old = provenance.weight_config(rgb, "single")
    old.pop("model.dropout")
    assert provenance.config_differences(old, provenance.weight_config(rgb, "single"), provenance.weight_config(rgb, "single")) == []
    added = cfg("model=posenet_rgb", "+model.feat_dim=128")
    assert provenance.config_differences(provenance.weight_config(rgb, "single"), provenance.weight_config(added, "single"),
                                 provenance.weight_config(rgb, "single")) == ["model.feat_dim: trained with '<absent>', now 128"]


def test_overrides_split_and_merge():
    assert xr.training_overrides(["table=table3", "table.scenes=[chess]", "runs.x=['a=1']", "sevenscenes_root=/d",
                                  "retrain=true", "hydra.verbose=true", "name=mine", "+stage=separate",
                                  "experiment=smoke", "data.root=/x"]) == ["experiment=smoke", "data.root=/x"]
    assert xr.merge_overrides(["data=rendered", "model.backbone=tiny", "encoding=jet"], ["encoding=single"],
                              ["data=sevenscenes"]) == ["model.backbone=tiny", "encoding=single", "data=sevenscenes"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("table.rows.posenet.run=nope", r"table\.rows\.posenet\.run=nope is not a key of runs"),
        ("table.rows.posenet.head=fused", r"table\.rows\.posenet\.head=fused: stage single reports the heads pose"),
        ("table.rows.dual_stream.stage=single", r"table\.rows\.dual_stream\.stage=single, but run dual_stream is a dual_stream"),
        ("table.improvement.model=other", r"table\.improvement\.model=other is not a row id"),
        ("table.rows.posenet.bayesian=1", r"table\.rows\.posenet\.bayesian=1: expected 0 \(deterministic\) or a number"),
        ("table.rows.posenet.head=pose/refind", r"table\.rows\.posenet\.head=pose/refind: stage single reports the "
                                                r"heads pose \(each also as <head>/refined"),
        ("table.rows.posenet_refined.bayesian=30", r"table\.rows\.posenet_refined: head=pose/refined with bayesian=30: "
                                                   r"a Bayesian evaluation is not refined"),
    ],
)
def test_bad_table_config_is_named(override, message, tmp_path):
    over = ["table=table4", override, f"paths.output_root={tmp_path}"]
    if "stage=single" in override:
        over.append("table.rows.dual_stream.head=pose")
    with pytest.raises(rp.ReproduceError, match=message):
        plan(over)


@pytest.mark.parametrize(
    ("override", "named"),
    [
        ("table.rows.posenet.bayesian=many", "table.rows.posenet.bayesian=many"),  # typed: an int
        ("table.rows.posenet.stgae=single", "table.rows.posenet.stgae"),           # no such key of a row
        ("table.conditions=normal", "table.conditions=normal"),                    # a list
    ],
)
def test_table_schema_refuses_wrong_keys_and_types_at_composition(override, named):
    with pytest.raises(Exception, match=re.escape(named)):
        compose_reproduce(["table=table4", override])


def test_table_spec_checks_a_plain_mapping_against_the_schema():
    """A table built in Python (not composed) gets the schema's checks from table_spec: a missing row key, a type."""
    cfg = compose_reproduce(["table=table4"])
    row = {"run": "posenet_rgb", "stage": "single", "head": "pose", "architecture": "PoseNet"}  # no input
    plain = OmegaConf.create({"table": {"name": "mine", "conditions": ["normal"], "rows": {"a": row}},
                              "runs": cfg.runs})
    with pytest.raises(rp.ReproduceError, match=r"table=mine: table\.rows\.a\.input: .*missing"):
        rp.table_spec(plain)
    plain.table.rows.a.input = "RGB"
    spec = rp.table_spec(plain)
    assert spec.title == "mine" and [(r.id, r.label, r.bayesian) for r in spec.rows] == [("a", "PoseNet (RGB)", 0)]
    plain.table.rows.a.bayesian = "lots"
    with pytest.raises(rp.ReproduceError, match=r"table\.rows\.a\.bayesian: Value 'lots'"):
        rp.table_spec(plain)
    # Hydra lets ``+`` add a key to a typed table; table_spec's schema check refuses it
    with pytest.raises(rp.ReproduceError, match=r"table=table4: table\.colour: Key 'colour' not in 'TableConfig'"):
        rp.table_spec(compose_reproduce(["table=table4", "+table.colour=red"]))


def test_command_line_error_names_the_key(tmp_path):
    """The Hydra app composes conf/reproduce.yaml and stops with the message (before training anything)."""
    env = {**os.environ, "RELOC_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-m", "reloc.reproduce", "table=table3", f"paths.output_root={tmp_path}"],
                          check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "sevenscenes_root=/path/to/7scenes" in proc.stderr + proc.stdout
    assert list((tmp_path / "tables" / "table3" / "hydra").glob("*/reproduce.log"))


def test_a_stage_after_one_that_trains_names_the_stage_it_starts_from(tmp_path):
    """A run with no stage trained yet: stage one trains because it has no final.ckpt, and each later stage because
    the stage right before it trains in this invocation (the reason names that stage, not stage one)."""
    plan = xr.RunPlan(key="dual_stream", scene=None, overrides=[], cfg=OmegaConf.create({"paths": {"exp_dir": str(tmp_path)}}),
                      stages=["separate", "finetune_fc", "finetune_all"])
    xr.check_plans([plan], retrain=False)
    assert plan.train == ["separate", "finetune_fc", "finetune_all"]
    assert "has no final.ckpt" in plan.reasons["separate"]
    assert plan.reasons["finetune_fc"] == "it starts from stage separate, trained in this invocation"
    assert plan.reasons["finetune_all"] == "it starts from stage finetune_fc, trained in this invocation"
