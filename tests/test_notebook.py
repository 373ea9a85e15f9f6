"""notebooks/analysis.ipynb and reloc.report.runs on one tiny trained run (three stages + a Bayesian evaluation).

The loader's numbers are checked against the files read here with json / csv / numpy; the executed notebook's
outputs against numbers read here from metrics.json.
"""

import base64
import csv
import io
import json
import os
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import nbformat
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from nbclient.exceptions import CellExecutionError
from PIL import Image

from conftest import compose_train
from fakedata import write_seven_scenes
from functools import partial

from reloc.report.evaluation import write_report
from reloc.scoring.run import evaluate as run_evaluate

evaluate = partial(run_evaluate, report=write_report)  # what the reloc.evaluate app runs
from reloc.common.paths import CONF_DIR
from reloc.report import runs
from reloc.experiment.runner import train

#: the tests share one trained run: keep them on one xdist worker under --dist loadgroup
pytestmark = pytest.mark.xdist_group("notebook")

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "analysis.ipynb"
LABELS = ["smoke/separate/eval-test", "smoke/finetune_fc/eval-test", "smoke/finetune_all/eval-test",
          "smoke/finetune_all/eval-test-bayes3"]
#: a few optimiser steps per stage: the notebook needs the files, not a good model
TINY = ["stages.separate.max_steps=4", "stages.separate.val_every=4", "stages.finetune_fc.max_steps=4",
        "stages.finetune_fc.val_every=4", "stages.finetune_all.max_steps=2", "stages.finetune_all.val_every=2"]


@pytest.fixture(scope="module")
def run(module_dir):
    """The dual-stream network's three stages on a fake 7-Scenes scene with a night sequence, plus
    `reloc.evaluate bayesian.samples=3` of the last stage."""
    base = module_dir
    common = ["experiment=smoke", f"paths.output_root={base / 'out'}", "trainer.enable_progress_bar=false"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RELOC_CACHE", str(base / "cache"))
        scene = write_seven_scenes(base / "data", sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,),
                                   test=(2, 3), size=(64, 48), conditions={"seq-03": "night"})
        data = ["data=sevenscenes", f"data.root={scene}"]
        train(compose_train([*data, "+stage=all", *TINY], base / "out"))
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            evaluate(compose("evaluate", overrides=[*common, *data, "bayesian.samples=3"]))
    exp = base / "out" / "smoke"
    return SimpleNamespace(base=base, exp=exp, bayes=exp / "finetune_all" / "eval-test-bayes3",
                           det=exp / "finetune_all" / "eval-test")


def read_json(path):
    return json.loads(Path(path).read_text())


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [r[k] for r in rows] for k in rows[0]}


# ------------------------------------------------------------------------------------ finding


def test_find_evaluations_from_experiment_stage_eval_glob_and_file(run):
    found = runs.find_evaluations(run.exp)
    assert [e.label for e in found] == LABELS
    assert [e.samples for e in found] == [0, 0, 0, 3] and [e.bayesian for e in found] == [False] * 3 + [True]
    assert [e.stage for e in found] == ["separate", "finetune_fc", "finetune_all", "finetune_all"]
    assert {e.run for e in found} == {"smoke"} and {e.split for e in found} == {"test"}
    # the primary head refined against the scene map: its rows are the refined_* columns of the head's file
    assert found[0].heads == ("color", "depth", "color/refined") and found[0].primary_head == "color"
    assert found[3].heads == ("color", "depth", "fused", "fused/refined") and found[3].primary_head == "fused"
    assert found[3].predictions == {**{h: run.bayes / f"predictions-{h}.csv" for h in ("color", "depth", "fused")},
                                    "fused/refined": run.bayes / "predictions-fused.csv"}

    assert [e.label for e in runs.find_evaluations(run.exp / "finetune_all")] == LABELS[2:]
    assert [e.folder for e in runs.find_evaluations(str(run.bayes))] == [run.bayes]
    assert [e.folder for e in runs.find_evaluations(run.det / "metrics.json")] == [run.det]
    assert [e.label for e in runs.find_evaluations(str(run.exp / "finetune_*"))] == LABELS[1:]
    # each folder once, in the order the paths are given
    assert [e.label for e in runs.find_evaluations([run.det, run.exp])] == [LABELS[2], *LABELS[:2], LABELS[3]]


def test_duplicate_labels_are_lengthened(run, tmp_path):
    for copy in ("a", "b"):
        shutil.copytree(run.det, tmp_path / copy / "smoke" / "finetune_all" / "eval-test")
    labels = [e.label for e in runs.find_evaluations([tmp_path / "a", tmp_path / "b"])]
    assert labels == ["a/smoke/finetune_all/eval-test", "b/smoke/finetune_all/eval-test"]


def test_runs_from_env(tmp_path):
    assert runs.runs_from_env({"RELOC_RUNS": f"x/one{os.pathsep} {os.pathsep}/y/two*"}) == ["x/one", "/y/two*"]
    (tmp_path / "outputs").mkdir()
    assert runs.runs_from_env({}, cwd=tmp_path) == [str(tmp_path / "outputs")]
    assert runs.runs_from_env({"RELOC_RUNS": ""}, cwd=tmp_path) == [str(tmp_path / "outputs")]


# ------------------------------------------------------------------------------------ loading


def test_loaded_numbers_are_the_files_numbers(run):
    for info in runs.find_evaluations(run.exp):
        ev = runs.load_evaluation(info)
        metrics = read_json(info.folder / "metrics.json")
        assert ev.metrics == metrics
        for head in metrics["heads"]:
            base, _, refined = head.partition("/")
            cols = read_csv(info.folder / f"predictions-{base}.csv")
            pred = ev.predictions[head]
            assert list(pred["path"]) == cols["path"] and list(pred["condition"]) == cols["condition"]
            for key in ("position_error_m", "orientation_error_deg", "gt_x", "pred_qz"):  # refined: refined_* columns
                col = key if not refined or key == "gt_x" else ("refined_" + key.removeprefix("pred_"))
                np.testing.assert_array_equal(pred[key], np.array(cols[col], dtype=np.float64))
            assert ("position_std_m" in pred) == info.bayesian
            # the summary's numbers are metrics.json's, and those are the CSV's medians
            rows = {r["condition"]: r for r in runs.summary_rows([ev]) if r["head"] == head}
            assert set(rows) == set(metrics["heads"][head]) == {"all", "normal", "night"}
            conds = np.array(cols["condition"])
            err = np.array(cols["refined_position_error_m" if refined else "position_error_m"], dtype=np.float64)
            for cond, r in rows.items():
                s = metrics["heads"][head][cond]
                assert (r["label"], r["n"], r["median_position_m"], r["within_1m_10deg"]) == \
                    (info.label, s["n"], s["median_position_m"], s["within_1m_10deg"])
                sel = np.ones(len(conds), bool) if cond == "all" else conds == cond
                assert r["median_position_m"] == pytest.approx(np.median(err[sel]), rel=1e-12)
    # a folder path loads the same as its record
    assert runs.load_evaluation(run.bayes).metrics == read_json(run.bayes / "metrics.json")


def test_rejection_curve_agrees_with_metrics_json(run):
    ev = runs.load_evaluation(run.bayes)
    metrics = read_json(run.bayes / "metrics.json")
    for head, u in metrics["uncertainty"].items():
        cols = ev.predictions[head]
        for std_key, err_key, by, med in (
            ("position_std_m", "position_error_m", "by_position_std", "median_position_m"),
            ("orientation_std_deg", "orientation_error_deg", "by_orientation_std", "median_orientation_deg"),
        ):
            keep = [r["keep"] for r in u["rejection"]]
            _, n, curve = runs.rejection_curve(cols[std_key], cols[err_key], keep)
            assert list(n) == [r["n"] for r in u["rejection"]]
            np.testing.assert_allclose(curve, [r[by][med] for r in u["rejection"]], rtol=1e-12)
    # by hand: keep the 2 of 4 frames with the smallest std (indices 3 and 1): median of 40 and 20
    _, n, med = runs.rejection_curve([3.0, 1.0, 2.0, 0.0], [10.0, 20.0, 30.0, 40.0], [1.0, 0.5, 0.25])
    assert list(n) == [4, 2, 1] and list(med) == [25.0, 30.0, 40.0]
    with pytest.raises(ValueError, match="keep fractions"):
        runs.rejection_curve([1.0], [1.0], [0.0])


def test_tables_and_activations_from_metrics(run):
    evals = [runs.load_evaluation(e) for e in runs.find_evaluations(run.exp)]
    metrics = read_json(run.det / "metrics.json")
    rows = runs.paper_rows(evals, heads=("fused",))
    assert [r["architecture"] for r in rows if r["condition"] == "all"] == [
        "smoke/finetune_fc/eval-test: Dual-stream CNN (stage 2)", "smoke/finetune_all/eval-test: Dual-stream CNN",
        "smoke/finetune_all/eval-test-bayes3: Bayesian Dual-stream CNN"]
    night = next(r for r in rows if r["architecture"].startswith(LABELS[2]) and r["condition"] == "night")
    assert night["median_position_m"] == metrics["heads"]["fused"]["night"]["median_position_m"]
    assert night["input"] == "RGB + MND"
    focus = runs.pick_focus(evals)
    assert focus.label == LABELS[2] and runs.pick_focus(evals, bayesian=True).label == LABELS[3]
    assert runs.pick_focus(evals, "finetune_fc/eval-test").label == LABELS[1]
    with pytest.raises(runs.RunsError, match="no evaluation"):
        runs.pick_focus(evals, "nope")
    args = runs.improvement_args(evals, focus)
    assert args["baseline"] == metrics["heads"]["color"] and args["model"] == metrics["heads"]["fused"]
    assert runs.improvement_args(evals, evals[0]) is None  # stage one has no fused head
    assert runs.activation_conditions(focus) == {c: metrics["activations"][c] for c in ("normal", "night")}


# ------------------------------------------------------------------------------------ bad input


def _eval_copy(run, dest):
    shutil.copytree(run.det, dest)
    return dest


def test_bad_folders_give_clear_errors(run, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(runs.RunsError, match=r"empty: no evaluation outputs.*metrics\.json and predictions\*\.csv"):
        runs.find_evaluations(empty)
    with pytest.raises(FileNotFoundError, match="missing-run"):
        runs.find_evaluations(tmp_path / "missing-run")
    with pytest.raises(FileNotFoundError, match="matches no"):
        runs.find_evaluations(str(tmp_path / "nothing-*"))
    with pytest.raises(runs.RunsError, match="not an evaluation folder"):
        runs.load_evaluation(empty)

    broken = _eval_copy(run, tmp_path / "broken")
    (broken / "metrics.json").write_text('{"heads": {')
    with pytest.raises(runs.RunsError, match=r"broken/metrics\.json: not valid JSON .*line 1"):
        runs.find_evaluations(broken)

    foreign = _eval_copy(run, tmp_path / "foreign")
    (foreign / "metrics.json").write_text(json.dumps({"accuracy": 0.9}))
    with pytest.raises(runs.RunsError, match=r"foreign/metrics\.json: not an evaluation's metrics\.json"):
        runs.load_evaluation(foreign)

    with pytest.raises(runs.RunsError, match=r"training stage's metrics\.json.*finetune_all/eval-test"):
        runs.read_metrics(run.exp / "finetune_all" / "metrics.json")

    bad_value = _eval_copy(run, tmp_path / "bad-value")
    m = read_json(bad_value / "metrics.json")
    m["heads"]["fused"]["night"]["median_position_m"] = "n/a"
    (bad_value / "metrics.json").write_text(json.dumps(m))
    with pytest.raises(runs.RunsError, match=r"heads\.fused\.night\.median_position_m: expected a finite number"):
        runs.find_evaluations(bad_value)

    short = _eval_copy(run, tmp_path / "short")
    lines = (short / "predictions-depth.csv").read_text().splitlines(keepends=True)
    (short / "predictions-depth.csv").write_text("".join(lines[:-2]))
    with pytest.raises(runs.RunsError, match=r"predictions-depth\.csv: 10 frames, but metrics\.json .* says 12"):
        runs.load_evaluation(short)

    no_head = _eval_copy(run, tmp_path / "no-head")
    (no_head / "predictions-color.csv").unlink()
    with pytest.raises(runs.RunsError, match="head 'color' but there is no predictions-color.csv"):
        runs.load_evaluation(no_head)


# ------------------------------------------------------------------------------------ the notebook


@pytest.fixture(scope="module")
def executed(run):
    figs = run.base / "figures"
    cwd = run.base / "cwd"
    cwd.mkdir()
    out = runs.execute_notebook(NOTEBOOK, run.base / "executed.ipynb", runs=[run.exp], cwd=cwd,
                                env={**os.environ, "RELOC_FIGURES": str(figs)}, timeout=300)
    return SimpleNamespace(nb=nbformat.read(out, as_version=4), figs=figs, cwd=cwd)


def outputs_of(nb):
    """(text of the streams and Markdown outputs, PNG images) of an executed notebook; fails on an error output."""
    texts, pngs = [], []
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        assert cell.execution_count is not None, f"cell not executed: {cell.source[:80]}"
        for o in cell.outputs:
            assert o.output_type != "error", f"{o.ename}: {o.evalue}"
            if o.output_type == "stream":
                texts.append(o.text)
            elif o.output_type in ("display_data", "execute_result"):
                texts.append(o.data.get("text/markdown", ""))
                if "image/png" in o.data:
                    pngs.append(Image.open(io.BytesIO(base64.b64decode(o.data["image/png"]))))
    return "\n".join(texts), pngs


def table_line(text, *cells):
    """The cells of the Markdown table line whose leading cells are ``cells``."""
    for line in text.splitlines():
        parts = [p.strip() for p in line.strip().strip("|").split("|")]
        if parts[:len(cells)] == list(cells):
            return parts
    raise AssertionError(f"no table line starting with {cells}")


def test_notebook_shows_the_runs_numbers_and_figures(run, executed):
    text, pngs = outputs_of(executed.nb)
    det, bayes = read_json(run.det / "metrics.json"), read_json(run.bayes / "metrics.json")
    for label in LABELS:
        assert label in text
    # the summary table: medians and fractions of a head and condition, as in metrics.json
    s = det["heads"]["fused"]["night"]
    line = table_line(text, LABELS[2], "dual-stream (fused)", "night")
    assert line[3:6] == [str(s["n"]), f"{s['median_position_m']:.3f}", f"{s['median_orientation_deg']:.2f}"]
    assert line[8] == f"{100 * s['within_1m_10deg']:.1f} %"
    # the paper-format table (Table IV columns): night-time position / orientation of the Bayesian dual-stream
    b = bayes["heads"]["fused"]
    line = table_line(text, f"{LABELS[3]}: Bayesian Dual-stream CNN", "RGB + MND")
    assert f"{b['night']['median_position_m']:.2f} m" in line and f"{b['all']['median_orientation_deg']:.2f}°" in line
    # the improvement over the colour stream, computed here
    c, f = det["heads"]["color"]["night"]["median_position_m"], s["median_position_m"]
    assert table_line(text, "Night-time")[3] == f"{100 * (c - f) / c:+.1f}%"
    # the uncertainty section: Spearman and the rejection medians of metrics.json
    u = bayes["uncertainty"]["fused"]
    rho = u["position"]["spearman"]
    assert table_line(text, "dual-stream (fused)", "100 % (12)")[4] == ("—" if rho is None else f"{rho:.2f}")
    half = u["rejection"][-1]
    assert table_line(text, "dual-stream (fused)", f"50 % ({half['n']})")[2] == \
        f"{half['by_position_std']['median_position_m']:.3f}"
    assert "skipping" not in text
    # five figures: cumulative (all runs, per condition), trajectory, uncertainty, activations
    assert len(pngs) == 5 and all(im.format == "PNG" and im.size[0] > 300 for im in pngs)
    assert sorted(p.name for p in executed.figs.iterdir()) == [
        "activations.png", "cumulative-all.png", "cumulative-conditions.png", "trajectory.png", "uncertainty-0.png"]
    assert list(executed.cwd.iterdir()) == []


def test_saved_notebook_has_no_outputs_and_reads_reloc_runs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.outputs == [] and c.execution_count is None for c in code)
    assert "RUNS = runs.runs_from_env()" in code[0].source
    assert nb.metadata.kernelspec.name == "python3"


def test_cli_skips_missing_sections_and_lists_runs(run, tmp_path, monkeypatch, capsys):
    """Stage one only: no fused head (no improvement table), no Bayesian evaluation; via the command line."""
    monkeypatch.setenv("RELOC_FIGURES", str(tmp_path / "figs"))
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "stage1.ipynb"
    assert runs.main(["--execute", str(NOTEBOOK), "--out", str(out), str(run.exp / "separate")]) == 0
    text, pngs = outputs_of(nbformat.read(out, as_version=4))
    assert "No Bayesian evaluation among the runs" in text and "has no fused head" in text
    assert len(pngs) == 4  # no uncertainty figure
    assert LABELS[0] in text and LABELS[1] not in text

    capsys.readouterr()
    assert runs.main([str(run.exp / "finetune_all")]) == 0
    printed = capsys.readouterr().out
    assert f"{LABELS[3]}: test split, Bayesian, 3 samples, heads color, depth, fused" in printed
    s = read_json(run.bayes / "metrics.json")["heads"]["depth"]["normal"]
    assert table_line(printed, LABELS[3], "depth stream", "normal")[4] == f"{s['median_position_m']:.3f}"


def test_kernel_is_this_python_and_a_failing_cell_is_reported(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[
        nbformat.v4.new_code_cell("import sys, os; print(sys.executable, os.getcwd())"),
        nbformat.v4.new_code_cell("raise RuntimeError('broken cell')"),
    ])
    src = tmp_path / "fails.ipynb"
    nbformat.write(nb, src)
    (tmp_path / "work").mkdir()
    with pytest.raises(CellExecutionError, match="broken cell"):
        runs.execute_notebook(src, tmp_path / "out.ipynb", cwd=tmp_path / "work", timeout=60)
    done = nbformat.read(tmp_path / "out.ipynb", as_version=4)
    assert done.cells[0].outputs[0].text.split() == [sys.executable, str(tmp_path / "work")]
    assert done.cells[1].outputs[0].ename == "RuntimeError"
    with pytest.raises(runs.RunsError, match="not a readable Jupyter notebook"):
        (tmp_path / "junk.ipynb").write_text("{ not json")
        runs.execute_notebook(tmp_path / "junk.ipynb", tmp_path / "x.ipynb")


def test_a_pattern_skips_its_other_matches(run, tmp_path):
    """A glob's checkpoints and stage metrics.json are skipped; a pattern with no evaluation at all is an error."""
    labels = [e.label for e in runs.find_evaluations(str(run.exp / "finetune_all" / "*"))]
    assert labels == LABELS[2:]
    (tmp_path / "x1").mkdir()
    with pytest.raises(runs.RunsError, match=r"x\*: none of its 1 matches holds evaluation outputs"):
        runs.find_evaluations(str(tmp_path / "x*"))
