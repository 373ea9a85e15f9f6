import os
import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from reloc.common.paths import CONF_DIR


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test caches rendered benchmarks and decoded frames under its own tmp folder."""
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "reloc-cache"))
    monkeypatch.setenv("WANDB_MODE", os.environ.get("WANDB_MODE", "offline"))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)


@pytest.fixture(scope="module")
def module_dir(tmp_path_factory, request):
    """A folder for one test module's shared trained runs, removed when the module is done unless one of its
    tests failed: a set of trained stages is several hundred MB, and a run of the suite trains dozens."""
    path = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    failed_before = request.session.testsfailed
    yield path
    if request.session.testsfailed == failed_before:
        shutil.rmtree(path, ignore_errors=True)


def compose_train(overrides: list[str], out: Path):
    """The real training config with test-sized settings, outputs under ``out``."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(
            "train",
            overrides=[
                "experiment=smoke",
                f"paths.output_root={out}",
                "trainer.enable_progress_bar=false",
                "trainer.enable_model_summary=false",
                *overrides,
            ],
        )


#: a few optimiser steps per stage: enough for weights that differ from their initialisation
TINY_BUDGET = [
    "stages.separate.max_steps=4", "stages.separate.val_every=4",
    "stages.finetune_fc.max_steps=4", "stages.finetune_fc.val_every=4",
    "stages.finetune_all.max_steps=2", "stages.finetune_all.val_every=2",
    "stages.single.max_steps=4", "stages.single.val_every=4",
    "evaluate_at_end=false",
]  # fmt: skip


def train_dual_and_posenet(scene: Path, out: Path) -> list[str]:
    """Train the dual-stream network (three stages, experiment ``smoke``) and a PoseNet RGB (``posenet``) on
    the 7-Scenes folder ``scene`` with :data:`TINY_BUDGET`, under ``out``; returns the data overrides used."""
    from reloc.experiment.runner import train

    common = ["data=sevenscenes", f"data.root={scene}"]
    train(compose_train([*common, *TINY_BUDGET, "+stage=all"], out))
    train(compose_train([*common, *TINY_BUDGET, "+stage=single", "model=posenet_rgb", "name=posenet"], out))
    return common
