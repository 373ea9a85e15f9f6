"""Refinement end to end: a tiny training run on the analytic room (tests/refine_scenes.py) builds the map beside
every stage, chooses nothing on test, reports refined heads (metrics.json, predictions.csv, the printed table), and
the Relocalizer and reloc.predict refine with the stage's map."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from conftest import TINY_BUDGET, compose_train
from refine_scenes import K, write_room_scene
from reloc.common.errors import RECALLS
from reloc.common.paths import CONF_DIR
from reloc.scoring.predictions import load_predictions

pytestmark = pytest.mark.xdist_group("refine_e2e")

BUDGET = [b for b in TINY_BUDGET if b != "evaluate_at_end=false"] + ["data.val_blocks=null", "data.short_side=56"]


@pytest.fixture(scope="module")
def run(module_dir):
    from reloc.experiment.runner import train
    from reloc.scoring.summary import results_table

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(module_dir / "cache"))
        scene = write_room_scene(module_dir / "data")
        data = ["data=sevenscenes", f"data.root={scene}"]
        cfg = compose_train([*data, *BUDGET, "+stage=all"], module_dir / "out")
        train(cfg)
        stage = module_dir / "out" / "smoke" / "finetune_all"
        results = {s: json.loads((stage.parent / s / "metrics.json").read_text())
                   for s in ("separate", "finetune_fc", "finetune_all")}
        return {"scene": scene, "stage": stage, "data": data, "cache": module_dir / "cache",
                "table": results_table(results), "out": module_dir / "out"}


def test_every_stage_has_a_map_and_thresholds_not_chosen_on_test(run):
    for s in ("separate", "finetune_fc", "finetune_all"):
        folder = run["stage"].parent / s
        info = json.loads((folder / "refine.json").read_text())
        assert (folder / "map.npz").is_file() and info["map"]["frames"] == 12  # every second of 24 training views
        # data.val_blocks=null on a scene without ValSplit: validation is the test split, so nothing is chosen on it
        assert info["accept"]["chosen_on"].startswith("config")


def test_metrics_json_reports_refined_heads_and_recalls_that_match_the_csv(run):
    m = json.loads((run["stage"] / "eval-test" / "metrics.json").read_text())
    assert list(m["heads"]) == ["color", "depth", "fused", "fused/refined"]
    assert set(m["heads"]["fused/refined"]) == set(m["heads"]["fused"]) == {"all", "normal"}
    for head, per_cond in m["heads"].items():
        for s in per_cond.values():
            assert set(RECALLS) <= set(s) and all(0.0 <= s[k] <= 1.0 for k in RECALLS)
    refined = m["heads"]["fused/refined"]["all"]
    assert "refined_fraction" in refined and "refined_fraction" not in m["heads"]["fused"]["all"]
    cols = load_predictions(run["stage"] / "eval-test" / "predictions.csv")
    for c in ("refined", "refined_x", "refined_qz", "refined_position_error_m", "refined_orientation_error_deg",
              "refine_inlier_fraction", "refine_rmse_m", "refine_degeneracy", "refine_margin", "refine_start"):
        assert c in cols
    pe, oe = cols["refined_position_error_m"], cols["refined_orientation_error_deg"]
    assert refined["recall_5cm_5deg"] == pytest.approx(np.mean((pe <= 0.05) & (oe <= 5.0)))
    assert refined["recall_2cm_2deg"] == pytest.approx(np.mean((pe <= 0.02) & (oe <= 2.0)))
    assert refined["refined_fraction"] == pytest.approx(np.mean(cols["refined"]))
    # a frame not accepted keeps the network's pose, bit for bit
    keep = cols["refined"] == 0
    refined_xyz = np.stack([cols[f"refined_{a}"] for a in "xyz"], 1)
    np.testing.assert_array_equal(refined_xyz[keep], cols["pred_xyz"][keep])
    # the analytic room is registered: the accepted frames are within millimetres
    acc = cols["refined"] == 1
    assert acc.any() and (pe[acc] < 0.005).all() and (oe[acc] < 0.5).all()
    assert m["refine"]["head"] == "fused/refined" and m["refine"]["status"]["accepted"] == int(acc.sum())


def test_the_printed_table_has_refined_rows(run):
    lines = run["table"].splitlines()
    assert "5cm/5°" in lines[0] and "flagged" in lines[0]
    i = next(k for k, line in enumerate(lines) if line.startswith("dual-stream (stage 3)"))
    assert lines[i + 1].startswith("  refined")


def test_relocalizer_refines_with_the_stage_map(run):
    from reloc.data.io import load_color, load_depth
    from reloc.inference.relocalizer import Relocalizer

    reloc = Relocalizer.from_checkpoint(run["stage"], backend="eager")
    assert reloc.refiner is not None and reloc.refiner.accept.chosen_on.startswith("config")
    cols = load_predictions(run["stage"] / "eval-test" / "predictions.csv")
    frame = run["scene"] / "seq-02" / "frame-000000"
    color = load_color(f"{frame}.color.png").transpose(1, 2, 0)
    depth = load_depth(f"{frame}.depth.png", 1000.0)[0]
    p = reloc.predict(color, depth, K)
    # eager arithmetic: the network's pose is evaluation's; the refinement from it is the same
    np.testing.assert_allclose(p.network_pose, [cols[f"pred_{k}"][0] for k in ("x", "y", "z", "qw", "qx", "qy", "qz")],
                               atol=1e-6)
    assert p.refined == bool(cols["refined"][0]) and p.refine_status in ("accepted", "rejected")
    np.testing.assert_allclose(p.pose, [cols[f"refined_{k}"][0] for k in ("x", "y", "z", "qw", "qx", "qy", "qz")],
                               atol=1e-6)
    assert set(p.fitness) == {"inlier_fraction", "rmse_m", "degeneracy", "visual_inliers", "margin",
                             "free_space_violation"}
    # without depth the frame cannot be refined, and says so
    q = reloc.predict(color, np.zeros_like(depth), K)
    assert q.refined is False and "too little depth" in q.refine_status
    off = Relocalizer.from_checkpoint(run["stage"], backend="eager", refine="none")
    assert off.refiner is None and off.predict(color, depth, K).refined is None
    # a refine config of its own keeps the map's free-space floor (measured when the stage set up its refiner)
    saved = json.loads((run["stage"] / "refine.json").read_text())
    stage_floor = saved["settings"]["free_space_floor"]
    own = Relocalizer.from_checkpoint(run["stage"], backend="eager",
                                      refine={**saved["settings"], "_target_": "reloc.refine.Refiner",
                                              "free_space_floor": stage_floor + 0.5, "accept": "auto"})
    assert own.refiner.free_space_floor == stage_floor


def test_predict_writes_refined_columns(run, tmp_path):
    from reloc.inference.folders import predict

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(run["cache"]))
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("predict", overrides=["experiment=smoke", f"paths.output_root={run['out']}", *run["data"],
                                                f"input={run['scene'] / 'seq-02'}", f"out_dir={tmp_path}",
                                                "backend=eager"])
        predict(cfg)
    from reloc.scoring.predictions import PREDICT_COLUMNS

    cols = load_predictions(tmp_path / "predictions.csv", PREDICT_COLUMNS)
    ev = load_predictions(run["stage"] / "eval-test" / "predictions.csv")
    np.testing.assert_array_equal(cols["refined"], ev["refined"])
    np.testing.assert_allclose(cols["pred_x"], ev["refined_x"], atol=1e-6)
    np.testing.assert_allclose(cols["network_x"], ev["pred_x"], atol=1e-6)


def test_refine_none_builds_no_map(module_dir, run):
    from reloc.experiment.runner import train

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(run["cache"]))
        cfg = compose_train([*run["data"], *BUDGET, "+stage=separate", "refine=none", "name=plain"], module_dir / "o2")
        train(cfg)
    folder = module_dir / "o2" / "plain" / "separate"
    assert not (folder / "map.npz").exists() and not (folder / "refine.json").exists()
    m = json.loads((folder / "eval-test" / "metrics.json").read_text())
    assert list(m["heads"]) == ["color", "depth"] and "refine" not in m


def test_evaluating_other_data_leaves_the_stage_map(run, module_dir):
    """reloc.evaluate on another dataset refines against that dataset's map and leaves the stage's own."""
    from hydra.utils import instantiate

    from reloc.experiment.checkpoints import load_module
    from reloc.scoring.refinement import stage_refiner

    other = write_room_scene(module_dir / "other", test_yaws=(90,))  # other files: another dataset
    stage = run["stage"]
    before = {n: (stage / n).read_bytes() for n in ("map.npz", "refine.json")}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(run["cache"]))
        cfg = compose_train(["data=sevenscenes", f"data.root={other}", *BUDGET], run["out"])
        dm = instantiate(cfg.data, _recursive_=False)
        refiner = stage_refiner(cfg.refine, load_module(stage / "final.ckpt"), dm, stage)
    assert refiner.scene.meta["dataset"] != json.loads(before["refine.json"])["map_dataset"]
    assert refiner.accept.chosen_on == "config (another dataset)"
    assert {n: (stage / n).read_bytes() for n in ("map.npz", "refine.json")} == before
