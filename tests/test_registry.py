"""The stage registry (reloc.experiment.registry) and the experiment folder layout (reloc.experiment.layout)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from lightning.pytorch.callbacks import ModelCheckpoint

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.experiment import layout as lay
from reloc.experiment.checkpoints import default_out_dir, find_checkpoint, resolve_checkpoint
from reloc.experiment.layout import ExperimentLayout, eval_folder_name, stage_dir_of
from reloc.experiment.registry import (
    DUAL_ORDER,
    FINAL_ORDER,
    FUSION_TRAINED_STAGES,
    HEAD_ORDER,
    HEADLINE_HEADS,
    PIPELINE,
    PREVIOUS,
    PRIMARY_ORDER,
    STAGE_HEADS,
    STAGE_INFO,
    STAGE_NAMES,
    STAGE_TABLE,
    primary_of,
    stage_chain,
)
from reloc.experiment.runner import Runner
from reloc.scoring.summary import results_table
from reloc.experiment.stages.modules import STAGES

SRC = Path(__file__).resolve().parents[1] / "src" / "reloc"


# ------------------------------------------------------------------------------- the registry


def test_registry_constants():
    assert STAGE_NAMES == ("separate", "finetune_fc", "finetune_all", "single")
    assert PIPELINE == ("separate", "finetune_fc", "finetune_all")
    assert PREVIOUS == {"finetune_fc": "separate", "finetune_all": "finetune_fc"}
    assert DUAL_ORDER == ("finetune_all", "finetune_fc", "separate")
    assert FINAL_ORDER == ("finetune_all", "finetune_fc", "separate", "single")
    assert FUSION_TRAINED_STAGES == ("finetune_fc", "finetune_all")
    assert STAGE_HEADS == {"separate": ("color", "depth"), "finetune_fc": ("color", "depth", "fused"),
                           "finetune_all": ("color", "depth", "fused"), "single": ("pose",)}
    assert HEAD_ORDER == ("color", "depth", "fused", "pose")
    assert PRIMARY_ORDER == ("fused", "pose", "color", "depth")
    assert HEADLINE_HEADS == (("fused",), ("pose",), ("color", "depth"))
    assert {s: STAGE_INFO[s].primary_head for s in STAGE_NAMES} == {
        "separate": "mean", "finetune_fc": "fused", "finetune_all": "fused", "single": "pose"}
    assert primary_of(("color", "depth")) == "color" and primary_of(HEAD_ORDER) == "fused"
    assert stage_chain("finetune_fc") == ("separate", "finetune_fc") and stage_chain("single") == ("single",)


def test_previous_chain_is_the_pipeline():
    # walking back from the last pipeline stage through PREVIOUS visits the pipeline in reverse
    chain = [PIPELINE[-1]]
    while chain[-1] in PREVIOUS:
        chain.append(PREVIOUS[chain[-1]])
    assert tuple(reversed(chain)) == PIPELINE
    assert {s.name for s in STAGE_TABLE if s.previous is not None} == set(PIPELINE[1:])
    for s in STAGE_TABLE:
        assert (s.model == "dual_stream") == (s.name in PIPELINE)
        assert s.previous is None or STAGE_INFO[s.previous].model == s.model
        assert stage_chain(s.name)[-1] == s.name
    assert set(FINAL_ORDER) == set(STAGE_NAMES) and FINAL_ORDER[: len(PIPELINE)] == DUAL_ORDER


def test_stage_classes_match_the_registry():
    assert tuple(STAGES) == STAGE_NAMES
    for name, cls in STAGES.items():
        info = STAGE_INFO[name]
        assert cls.stage_name == info.name == name
        assert tuple(cls.report_heads) == info.heads
        assert cls.primary_head(cls.__new__(cls)) == info.primary_head  # a constant per class
        assert cls.stage_info is info


def test_registry_and_layout_import_no_torch():
    code = ("import sys, reloc.experiment.registry, reloc.experiment.layout; "
            "heavy = [m for m in ('torch', 'lightning', 'omegaconf') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_results_table_labels():
    m = {"all": {"n": 3, "median_position_m": 1.0, "median_orientation_deg": 2.0}}
    results = {s: {"test": {h: m for h in STAGE_HEADS[s]}} for s in STAGE_NAMES}
    results["baseline"] = {"test": {"pose": m}, "baseline": "posenet_rgb"}
    labels = [line[:26].rstrip() for line in results_table(results).splitlines()[2:-1]]
    assert labels == ["colour stream (stage 1)", "depth stream (stage 1)", "dual-stream (stage 2)",
                      "dual-stream (stage 3)", "PoseNet", "PoseNet RGB, same budget"]


# ------------------------------------------------------------------------------- the layout


def test_layout_paths(tmp_path):
    lo = ExperimentLayout(tmp_path)
    d = tmp_path / "finetune_fc"
    assert lo.stage_dir("finetune_fc") == d and stage_dir_of(d / "final.ckpt") == d
    assert lo.final("finetune_fc") == d / "final.ckpt"
    assert lo.last("finetune_fc") == d / "last.ckpt"
    assert lo.best("finetune_fc") == d / "best.ckpt"
    assert lo.metrics_json("finetune_fc") == d / "metrics.json"
    assert lo.metrics_csv("finetune_fc") == d / "metrics.csv"
    assert lo.config("finetune_fc") == d / "config.yaml"
    assert lo.eval_dir("finetune_fc", "test") == d / "eval-test"
    assert lo.eval_dir("finetune_fc", "val", samples=30) == d / "eval-val-bayes30"
    assert lo.baseline_dir("posenet_rgb") == tmp_path / "baseline-posenet_rgb"
    assert (lay.FINAL_STEM, lay.LAST_STEM, lay.BEST_STEM) == ("final", "last", "best")
    assert set(lay.STAGE_FILES) == {"final.ckpt", "last.ckpt", "best.ckpt", "metrics.json", "metrics.csv",
                                    "config.yaml"}
    # reloc.evaluate's default output folders
    assert default_out_dir(lo.final("separate"), "test", 0) == lo.eval_dir("separate", "test")
    assert default_out_dir(lo.final("separate"), "test", 30) == lo.eval_dir("separate", "test", 30)
    assert default_out_dir(lo.best("separate"), "val", 0) == lo.stage_dir("separate") / "eval-val-best"
    assert default_out_dir(lo.final("single"), "mine", 0, prefix="predict") == lo.stage_dir("single") / "predict-mine"
    assert eval_folder_name("train", 5, "best") == "eval-train-bayes5-best"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 4, "seq-02": 2}, train=(1,), test=(2,), size=(64, 48))


def test_layout_is_what_the_runner_writes(scene, tmp_path):
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}"], tmp_path)
    runner = Runner(cfg)
    exp = tmp_path / "smoke"
    assert runner.exp_dir == exp.resolve() and runner.layout.exp_dir == runner.exp_dir
    for stage in STAGE_NAMES:
        d = runner.exp_dir / stage
        assert runner.layout.stage_dir(stage) == d
        assert runner.layout.final(stage) == d / "final.ckpt"
        assert runner.layout.eval_dir(stage, "test") == d / "eval-test"
    # the checkpoint callbacks of a stage write last.ckpt and best.ckpt into its folder
    stage_dir = runner.layout.stage_dir("separate")
    trainer = runner.build_trainer("separate", stage_dir)
    written = sorted(Path(cb.dirpath) / f"{cb.filename}{cb.FILE_EXTENSION}"
                     for cb in trainer.callbacks if isinstance(cb, ModelCheckpoint))
    assert written == sorted([runner.layout.best("separate"), runner.layout.last("separate")])
    csv_logger = trainer.loggers[0]
    assert Path(csv_logger.log_dir) / "metrics.csv" == runner.layout.metrics_csv("separate")
    # the same-budget baseline trains in baseline-<model>/
    assert runner.baseline_config("posenet_rgb").paths.exp_dir == str(runner.layout.baseline_dir("posenet_rgb"))
    # the checkpoint lookup of reloc.evaluate: the most trained stage's final.ckpt
    lo = runner.layout
    with pytest.raises(FileNotFoundError, match="final.ckpt"):
        find_checkpoint(cfg)
    for stage in reversed(FINAL_ORDER):  # least trained first: each new one is what a run folder stands for
        lo.stage_dir(stage).mkdir(parents=True, exist_ok=True)
        lo.final(stage).touch()
        assert resolve_checkpoint(runner.exp_dir) == lo.final(stage)
        if stage in PIPELINE:
            assert find_checkpoint(cfg) == (lo.final(stage), True)
    assert resolve_checkpoint(lo.stage_dir("separate")) == lo.final("separate")
    single = compose_train(["data=sevenscenes", f"data.root={scene}", "+stage=single"], tmp_path)
    assert find_checkpoint(single) == (lo.final("single"), True)


# ------------------------------------------------------------------------------- one place for the names


def _docstring_nodes(tree: ast.AST) -> set[int]:
    """Ids of the string constants that are docstrings (or other bare string statements)."""
    return {id(node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)}


#: modules allowed to spell "final.ckpt" in code (the layout itself); paths relative to src/reloc
ALLOWED = {"experiment/layout.py"}


def test_only_the_layout_spells_final_ckpt():
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel in ALLOWED:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docs = _docstring_nodes(tree)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
                    and "final.ckpt" in node.value):
                offenders.append(f"{rel}:{node.lineno}")
    assert not offenders, f"spell it reloc.experiment.layout.FINAL: {offenders}"


def test_top_level_names_are_lazy():
    code = ("import sys, reloc; assert 'torch' not in sys.modules, 'import reloc loaded torch'; "
            "from reloc import Relocalizer, RelocDataModule, build_model, SceneMap, Refiner; "
            "assert Relocalizer.__module__ == 'reloc.inference.relocalizer' and callable(build_model)")
    subprocess.run([sys.executable, "-c", code], check=True)
