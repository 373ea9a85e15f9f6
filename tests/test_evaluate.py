"""reloc.evaluate and the evaluation core on one tiny trained run (dual-stream, three stages; and a PoseNet).

The numbers in the files are checked against independent numpy computations from the files themselves
(and the dataset's own pose files), not against reloc.common.geometry / reloc.common.errors.
"""

import csv
import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import reloc.report
from conftest import compose_train
from fakedata import quat_to_matrix, write_seven_scenes
from reloc.experiment.checkpoints import CheckpointError
from functools import partial

from reloc.report.evaluation import write_report
from reloc.scoring.run import evaluate as run_evaluate

evaluate = partial(run_evaluate, report=write_report)  # what the reloc.evaluate app runs
from reloc.experiment.checkpoints import load_module
from reloc.scoring.scorer import EvaluationError, check_ground_truth, run_model
from reloc.common.paths import CONF_DIR
from reloc.experiment.runner import train

THRESHOLDS = ((0.25, 5.0), (0.5, 5.0), (1.0, 10.0))
ACT = {"colour (concat)": "activation_colour_concat", "depth (concat)": "activation_depth_concat",
       "fused": "activation_fused"}


@pytest.fixture(scope="module")
def run(module_dir):
    """Train the dual-stream network (three stages) and a PoseNet once; snapshot what training wrote."""
    base = module_dir / "evalrun"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(base / "cache"))
        scene = write_seven_scenes(base / "data", sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,),
                                   test=(2, 3), size=(64, 48), conditions={"seq-03": "night"})
        common = ["data=sevenscenes", f"data.root={scene}"]
        train(compose_train([*common, "+stage=all"], base / "out"))
        train(compose_train([*common, "+stage=single", "model=posenet_rgb", "name=posenet"], base / "out"))
    exp = base / "out" / "smoke"
    snap = {p.name: p.read_bytes() for p in (exp / "finetune_all" / "eval-test").iterdir()}
    return SimpleNamespace(base=base, scene=scene, out=base / "out", exp=exp, common=common,
                           stage_metrics=json.loads((exp / "finetune_all" / "metrics.json").read_text()),
                           snapshot=snap)


def eval_overrides(run, *extra):
    return ["experiment=smoke", f"paths.output_root={run.out}", "trainer.enable_progress_bar=false", *run.common, *extra]


def compose_eval(run, *extra):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("evaluate", overrides=eval_overrides(run, *extra))


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    num = {k: np.array(v, dtype=np.float64) for k, v in cols.items()
           if k not in ("path", "sequence", "condition", "refine_start", "refine_status")}
    return cols, num


def no_temp_files(folder):
    return [p.name for p in Path(folder).rglob("*") if ".tmp" in p.name or p.name.startswith(".")]


# --------------------------------------------------------------------------------- agreement


def test_training_writes_predictions_with_the_core(run):
    assert {"predictions.csv", "predictions-color.csv", "predictions-depth.csv", "predictions-fused.csv",
            "metrics.json"} <= set(run.snapshot)
    ev = json.loads(run.snapshot["metrics.json"])
    assert ev["heads"] == run.stage_metrics["test"]
    assert ev["primary_head"] == "fused" and ev["stage"] == "finetune_all"
    assert run.snapshot["predictions.csv"] == run.snapshot["predictions-fused.csv"]
    for stage in ("separate", "finetune_fc", "finetune_all"):
        assert (run.exp / stage / "eval-test" / "metrics.json").is_file()
    assert not no_temp_files(run.exp)


def test_cli_finds_the_run_and_reproduces_training(run, tmp_path):
    """`python -m reloc.evaluate` with the training overrides: same medians, same per-frame file; cwd untouched."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = {**os.environ, "RELOC_CACHE": str(tmp_path / "cache"), "HYDRA_FULL_ERROR": "1"}
    proc = subprocess.run([sys.executable, "-m", "reloc.evaluate", *eval_overrides(run)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = run.exp / "finetune_all" / "eval-test"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(run.exp / "finetune_all" / "final.ckpt")
    assert metrics["heads"] == run.stage_metrics["test"]  # exactly, every head and condition
    assert (out / "predictions.csv").read_bytes() == run.snapshot["predictions.csv"]
    assert list(cwd.iterdir()) == [], "Hydra or the evaluation wrote into the working directory"
    assert "dual-stream (fused)" in proc.stdout
    assert not no_temp_files(out)


# ------------------------------------------------------------------------------- the files


@pytest.fixture(scope="module")
def evaluated(run, module_dir):
    out = module_dir / "eval" / "det"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(run.base / "cache"))
        metrics = evaluate(compose_eval(run, f"out_dir={out}"))
    return out, metrics


def test_predictions_csv_against_independent_errors(run, evaluated):
    out, metrics = evaluated
    for head in ("color", "depth", "fused"):
        cols, num = read_csv(out / f"predictions-{head}.csv")
        assert len(cols["path"]) == 12
        gt = np.stack([num[f"gt_{k}"] for k in ("x", "y", "z")], 1)
        pred = np.stack([num[f"pred_{k}"] for k in ("x", "y", "z")], 1)
        qg = np.stack([num[f"gt_q{k}"] for k in "wxyz"], 1)
        qp = np.stack([num[f"pred_q{k}"] for k in "wxyz"], 1)
        np.testing.assert_allclose(np.linalg.norm(qp, axis=1), 1.0, atol=1e-12)
        assert (qp[:, 0] >= 0).all() and (qg[:, 0] >= 0).all()
        pos = np.sqrt(((pred - gt) ** 2).sum(1))
        dot = np.abs((qp * qg).sum(1) / np.linalg.norm(qg, axis=1))
        ori = np.degrees(2 * np.arccos(np.clip(dot, 0, 1)))
        np.testing.assert_allclose(num["position_error_m"], pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(num["orientation_error_deg"], ori, rtol=0, atol=1e-6)
    # ground truth is the dataset's own pose files, conditions from condition.txt
    for path, cond, seq, i in zip(cols["path"], cols["condition"], cols["sequence"], range(12)):
        T = np.loadtxt(path.replace(".color.png", ".pose.txt"))
        np.testing.assert_allclose(gt[i], T[:3, 3], atol=1e-6)
        np.testing.assert_allclose(quat_to_matrix(qg[i]), T[:3, :3], atol=1e-5)
        assert seq in ("seq-02", "seq-03") and cond == ("night" if seq == "seq-03" else "normal")
    assert (out / "predictions.csv").read_bytes() == (out / "predictions-fused.csv").read_bytes()
    assert "position_std_m" not in cols


def test_metrics_json_against_the_csv(evaluated):
    out, _ = evaluated
    metrics = json.loads((out / "metrics.json").read_text())
    # the primary head is also refined against the scene map: "fused/refined", its rows the refined_* columns
    assert metrics["primary_head"] == "fused" and set(metrics["heads"]) == {"color", "depth", "fused", "fused/refined"}
    for head, per_cond in metrics["heads"].items():
        base, _, refined = head.partition("/")
        cols, num = read_csv(out / f"predictions-{base}.csv")
        conds = np.array(cols["condition"])
        assert set(per_cond) == {"all", "normal", "night"}
        pre = "refined_" if refined else ""
        for cond, s in per_cond.items():
            sel = np.ones(len(conds), bool) if cond == "all" else conds == cond
            p, o = num[f"{pre}position_error_m"][sel], num[f"{pre}orientation_error_deg"][sel]
            assert s["n"] == sel.sum()
            assert s["median_position_m"] == pytest.approx(np.median(p), rel=1e-12)
            assert s["median_orientation_deg"] == pytest.approx(np.median(o), rel=1e-12)
            assert s["mean_position_m"] == pytest.approx(p.mean(), rel=1e-12)
            assert s["mean_orientation_deg"] == pytest.approx(o.mean(), rel=1e-12)
            for m, d in THRESHOLDS:
                assert s[f"within_{m:g}m_{d:g}deg"] == pytest.approx(((p <= m) & (o <= d)).mean())
    # Fig. 2's activations: per condition, the means of the per-frame columns
    cols, num = read_csv(out / "predictions.csv")
    conds = np.array(cols["condition"])
    acts = metrics["activations"]
    assert set(acts) == {"all", "normal", "night"}
    for cond, stats in acts.items():
        sel = np.ones(len(conds), bool) if cond == "all" else conds == cond
        assert set(stats) == set(ACT)
        for key, col in ACT.items():
            assert stats[key] == pytest.approx(num[col][sel].mean(), rel=1e-12)
            assert stats[key] >= 0  # after ReLU
    assert not no_temp_files(out)


def test_activations_are_the_halves_of_concat(run, evaluated):
    """The colour half / depth half of `concat` and `fused_feat`, straight from the network."""
    out, _ = evaluated
    module = load_module(run.exp / "finetune_all" / "final.ckpt").eval()
    from reloc.data.datamodule import RelocDataModule

    dm = RelocDataModule(source="7scenes", root=str(run.scene), short_side=56, eval_batch_size=32,
                         cache_dir=str(run.base / "cache" / "frames"))
    dm.use_encoding(module.preprocess.encoding_spec)  # the inputs the evaluation had (encoded once, cached)
    batch = next(iter(dm.test_dataloader()))
    with torch.no_grad():
        o = module.model(*module.net_inputs(module.preprocess(batch, train=False)))
    half = o["concat"].shape[1] // 2
    _, num = read_csv(out / "predictions.csv")
    np.testing.assert_allclose(num["activation_colour_concat"], o["concat"][:, :half].double().mean(1), rtol=1e-6)
    np.testing.assert_allclose(num["activation_depth_concat"], o["concat"][:, half:].double().mean(1), rtol=1e-6)
    np.testing.assert_allclose(num["activation_fused"], o["fused_feat"].double().mean(1), rtol=1e-6)


def test_report_uses_the_report_interfaces(run, tmp_path, monkeypatch):
    calls = {}

    def paper_table(rows, title=None):
        calls["table"] = (rows, title)
        return "| table |\n"

    def cumulative_histogram(runs, out, title=None):
        calls.setdefault("cumulative", []).append(runs)
        Path(out).write_bytes(b"png")
        return Path(out)

    def trajectory_plot(gt_xyz, pred_xyz, out, train_xyz=None, title=None, up_axis="auto", sequence=None):
        calls["trajectory"] = (gt_xyz, pred_xyz, train_xyz, sequence)
        Path(out).write_bytes(b"png")
        return Path(out)

    def activation_bars(stats, out, title=None):
        calls["activations"] = stats
        Path(out).write_bytes(b"png")
        return Path(out)

    tables = types.ModuleType("reloc.report.tables")
    tables.paper_table = paper_table
    figures = types.ModuleType("reloc.report.figures")
    figures.cumulative_histogram, figures.trajectory_plot, figures.activation_bars = (
        cumulative_histogram, trajectory_plot, activation_bars)
    monkeypatch.setitem(sys.modules, "reloc.report.tables", tables)
    monkeypatch.setitem(sys.modules, "reloc.report.figures", figures)
    monkeypatch.setattr(reloc.report, "tables", tables, raising=False)
    monkeypatch.setattr(reloc.report, "figures", figures, raising=False)
    out = tmp_path / "report"
    metrics = evaluate(compose_eval(run, f"out_dir={out}"))

    rows, title = calls["table"]
    assert isinstance(title, str)
    assert {(r["input"], r["condition"]) for r in rows} >= {("RGB", "all"), ("MND", "night"), ("RGB + MND", "normal")}
    for r in rows:
        assert {"architecture", "input", "condition", "median_position_m", "median_orientation_deg"} <= set(r)
        assert isinstance(r["median_position_m"], float) and isinstance(r["architecture"], str)
    fused_all = next(r for r in rows if r["input"] == "RGB + MND" and r["condition"] == "all")
    assert fused_all["median_position_m"] == metrics["heads"]["fused"]["all"]["median_position_m"]
    runs = calls["cumulative"][0]
    assert len(runs) == 4 and "dual-stream (fused), refined" in runs  # the three heads and the refined one
    for v in runs.values():
        assert set(v) == {"position_error_m", "orientation_error_deg"} and v["position_error_m"].shape == (12,)
    assert set(calls["cumulative"][1]) == {"normal", "night"}
    gt, pred, train_xyz, sequence = calls["trajectory"]
    assert list(sequence) == ["seq-02"] * 6 + ["seq-03"] * 6  # so the plot breaks its lines between sequences
    assert gt.shape == (12, 3) and pred.shape == (12, 3) and train_xyz.shape == (12, 3)
    T = np.loadtxt(run.scene / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(train_xyz[0], T[:3, 3], atol=1e-9)  # the training split's path
    assert set(calls["activations"]) == {"normal", "night"}
    assert set(calls["activations"]["night"]) == {"colour (concat)", "depth (concat)", "fused"}
    assert {"table.md", "cumulative.png", "cumulative-conditions.png", "trajectory.png", "activations.png"} <= {
        p.name for p in out.iterdir()}
    assert "report_errors" not in metrics and not no_temp_files(out)


def test_report_failure_keeps_predictions_and_metrics(run, tmp_path, monkeypatch):
    figures = types.ModuleType("reloc.report.figures")

    def broken(*a, **k):
        raise RuntimeError("plotting broke")

    figures.cumulative_histogram = figures.trajectory_plot = figures.activation_bars = broken
    monkeypatch.setitem(sys.modules, "reloc.report.figures", figures)
    monkeypatch.setattr(reloc.report, "figures", figures, raising=False)
    out = tmp_path / "broken"
    metrics = evaluate(compose_eval(run, f"out_dir={out}"))
    assert any("plotting broke" in e for e in metrics["report_errors"])
    assert (out / "predictions.csv").is_file() and json.loads((out / "metrics.json").read_text())["heads"]
    assert not list(out.glob("*.png")) and not no_temp_files(out)


def test_real_report_files(run, tmp_path):
    pytest.importorskip("reloc.report.figures")
    pytest.importorskip("reloc.report.tables")
    out = tmp_path / "real"
    metrics = evaluate(compose_eval(run, f"out_dir={out}"))
    assert "report_errors" not in metrics, metrics.get("report_errors")
    for name in ("cumulative.png", "cumulative-conditions.png", "trajectory.png", "activations.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "|" in (out / "table.md").read_text()


# ------------------------------------------------------------------------------- Bayesian


def test_bayesian_sampling_outputs(run):
    metrics = evaluate(compose_eval(run, "bayesian.samples=4"))
    out = run.exp / "finetune_all" / "eval-test-bayes4"
    assert Path(metrics["files"]["predictions"]).name == "predictions.csv" and (out / "metrics.json").is_file()
    assert metrics["samples"] == 4 and metrics["bayesian"] == {"samples": 4, "dropout": True}
    for head in ("color", "depth", "fused"):
        cols, num = read_csv(out / f"predictions-{head}.csv")
        ps, os_ = num["position_std_m"], num["orientation_std_deg"]
        assert (ps > 0).all() and (os_ > 0).all()
        p, o = num["position_error_m"], num["orientation_error_deg"]
        u = metrics["uncertainty"][head]

        def rank(x):
            return np.argsort(np.argsort(x)).astype(float)

        for kind, std, err in (("position", ps, p), ("orientation", os_, o)):
            assert u[kind]["pearson"] == pytest.approx(np.corrcoef(std, err)[0, 1], abs=1e-9)
            assert u[kind]["spearman"] == pytest.approx(np.corrcoef(rank(std), rank(err))[0, 1], abs=1e-9)
        assert [r["keep"] for r in u["rejection"]] == [0.9, 0.75, 0.5]
        for r in u["rejection"]:
            k = r["n"]
            assert k == round(r["keep"] * 12)
            keep = np.argsort(ps)[:k]
            assert r["by_position_std"]["median_position_m"] == pytest.approx(np.median(p[keep]), rel=1e-12)
            keep = np.argsort(os_)[:k]
            assert r["by_orientation_std"]["median_orientation_deg"] == pytest.approx(np.median(o[keep]), rel=1e-12)
    assert not no_temp_files(out)


# --------------------------------------------------------------------------- choosing runs


def test_stage_choice_and_posenet(run, tmp_path):
    m = evaluate(compose_eval(run, "+stage=separate", f"out_dir={tmp_path / 's1'}"))
    assert m["checkpoint"] == str(run.exp / "separate" / "final.ckpt")
    assert set(m["heads"]) == {"color", "depth", "color/refined"} and m["primary_head"] == "color"
    assert set(m["activations"]["all"]) == {"colour (concat)", "depth (concat)"}  # stage one's fusion is untrained
    assert evaluate(compose_eval(run, "+stage=finetune_fc", f"out_dir={tmp_path / 's2'}"))["stage"] == "finetune_fc"
    m = evaluate(compose_eval(run, "model=posenet_rgb", "name=posenet", f"out_dir={tmp_path / 'p'}"))
    assert m["stage"] == "single" and set(m["heads"]) == {"pose", "pose/refined"} and "activations" not in m
    cols, _ = read_csv(tmp_path / "p" / "predictions.csv")
    assert not any(c.startswith("activation_") for c in cols)
    trained = json.loads((run.out / "posenet" / "single" / "metrics.json").read_text())
    assert m["heads"] == trained["test"]
    # ckpt_path= names any checkpoint; its out_dir default is beside it, named after it
    m = evaluate(compose_eval(run, f"ckpt_path={run.exp / 'finetune_fc' / 'best.ckpt'}", "report=false"))
    assert m["stage"] == "finetune_fc"
    assert (run.exp / "finetune_fc" / "eval-test-best" / "metrics.json").is_file()


# ------------------------------------------------------------------------------- bad input


def test_foreign_checkpoint(run, tmp_path):
    bad = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, bad)
    with pytest.raises(CheckpointError, match="not a reloc checkpoint"):
        evaluate(compose_eval(run, f"ckpt_path={bad}"))
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        evaluate(compose_eval(run, f"ckpt_path={tmp_path / 'junk.ckpt'}"))
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        evaluate(compose_eval(run, f"ckpt_path={tmp_path / 'missing.ckpt'}"))


def test_no_checkpoint_names_the_training_command(run):
    over = eval_overrides(run, "name=never-trained", "bayesian.samples=3")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("evaluate", overrides=over)
    with pytest.raises(FileNotFoundError, match=r"python -m reloc\.train .*name=never-trained") as e:
        evaluate(cfg, overrides=over)
    msg = str(e.value)
    assert "finetune_all/final.ckpt" in msg and f"data.root={run.scene}" in msg and "bayesian" not in msg
    over = eval_overrides(run, "+stage=finetune_fc", "name=never-trained")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("evaluate", overrides=over)
    with pytest.raises(FileNotFoundError, match=r"\+stage=finetune_fc"):
        evaluate(cfg, overrides=over)


def test_frames_without_ground_truth(run, tmp_path, monkeypatch):
    from reloc.data.datamodule import RelocDataModule

    real = RelocDataModule.dataset

    def nan_pose(self, stage):
        ds = real(self, stage)
        if stage == "test":
            ds.frames[1].pose[:] = np.nan
        return ds

    monkeypatch.setattr(RelocDataModule, "dataset", nan_pose)
    with pytest.raises(EvaluationError, match=r"cannot score split 'test'.*1 of 12 frames have no usable ground-truth"):
        evaluate(compose_eval(run, f"out_dir={tmp_path / 'nan'}"))
    assert not (tmp_path / "nan" / "metrics.json").exists()
    # the core checks every batch too (finite, and a quaternion that is not zero)
    module = load_module(run.exp / "separate" / "final.ckpt")
    batch = {"color": torch.zeros(2, 3, 56, 74, dtype=torch.uint8), "depth": torch.ones(2, 1, 56, 74),
             "K": torch.eye(3).repeat(2, 1, 1), "pose": torch.tensor([[0, 0, 0, 1, 0, 0, 0.0], [0, 0, 0, 0, 0, 0, 0.0]]),
             "path": ["a.png", "b.png"], "sequence": ["s", "s"], "condition": ["normal", "normal"]}
    with pytest.raises(EvaluationError, match="zero quaternion in the first, b.png"):
        run_model(module, [batch])
    with pytest.raises(EvaluationError, match="non-finite"):
        check_ground_truth(torch.tensor([[np.inf, 0, 0, 1, 0, 0, 0]]), ["c.png"])


def test_unwritable_output_folder(run, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="not writable.*out_dir="):
        evaluate(compose_eval(run, f"out_dir={blocker / 'eval'}"))


def test_bad_split_and_samples(run):
    with pytest.raises(ValueError, match="split='nope'"):
        evaluate(compose_eval(run, "split=nope"))
    with pytest.raises(ValueError, match="bayesian.samples=-1"):
        evaluate(compose_eval(run, "bayesian.samples=-1"))


def test_interrupted_write_leaves_old_files_and_no_temp_files(run, tmp_path, monkeypatch):
    out = tmp_path / "atomic"
    evaluate(compose_eval(run, f"out_dir={out}", "report=false"))
    before = (out / "metrics.json").read_bytes()
    real_replace = os.replace

    def killed_before_rename(src, dst):  # metrics.json's temporary file is complete, the rename never happens
        if Path(dst).name == "metrics.json":
            assert Path(src).is_file() and Path(src).parent == out
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed_before_rename)
    with pytest.raises(KeyboardInterrupt):
        evaluate(compose_eval(run, f"out_dir={out}", "report=false", "split=val"))
    assert (out / "metrics.json").read_bytes() == before
    assert not no_temp_files(out)
    shutil.rmtree(out)
