import contextlib
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_dir

from reloc.common.paths import CONF_DIR


#: the devices of the device-agnostic tensor tests (the ``device`` fixture): the CPU, and CUDA where there is one
DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")),
]


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Kornia-style: the test runs once per device of :data:`DEVICES` (its name, as torch functions take it)."""
    return request.param


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    """Kornia-style: the test runs once per floating-point precision."""
    return request.param


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test caches rendered benchmarks and decoded frames under its own tmp folder."""
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "reloc-cache"))
    monkeypatch.setenv("WANDB_MODE", os.environ.get("WANDB_MODE", "offline"))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` the tests that share trained runs go to one xdist worker together, so those runs
    are built once, not once per worker: the tests of a module whose fixtures use :func:`module_dir` (group
    ``<module>:shared``), and every test of the session-wide :func:`tiny_runs` (group ``tiny_runs``: no worker
    waits on the other's build). A module's other tests, and tests with an ``xdist_group`` mark of their own, are
    left as they are (scheduled one by one)."""
    for item in items:
        names = getattr(item, "fixturenames", ())
        if item.get_closest_marker("xdist_group") is not None:
            continue
        if "tiny_runs" in names:
            item.add_marker(pytest.mark.xdist_group("tiny_runs"))
        elif "module_dir" in names:
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}:shared"))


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


@contextlib.contextmanager
def _built_once(tmp_path_factory, name: str):
    """A folder for a session-wide shared build, made once for the whole run: under xdist the workers share it
    (the first one builds it while holding a file lock, the others wait and reuse it). Yields ``(folder, build)``:
    ``build`` is False when the folder is already complete."""
    from filelock import FileLock

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    root = tmp_path_factory.getbasetemp()
    if worker is not None:  # <basetemp>/popen-gwN: the parent is the run's, shared by the workers
        root = root.parent
    folder, done = root / name, root / f"{name}.done"
    with FileLock(str(root / f"{name}.lock")):
        build = not done.exists()
        if build:
            shutil.rmtree(folder, ignore_errors=True)  # what a failed build left
            folder.mkdir(parents=True)
        yield folder, build
        if build:
            done.touch()


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """:func:`train_dual_and_posenet` on a small 7-Scenes scene (seq-01: 10 training frames, seq-02: 5 test frames,
    64 x 48), built once per test run (shared by the xdist workers; its own ``RELOC_CACHE``). Read-only: a test
    that writes into the run (reloc.evaluate does) copies ``out`` first."""
    from fakedata import write_seven_scenes

    with _built_once(tmp_path_factory, "tiny-runs") as (base, build):
        scene, out = base / "data" / "chess", base / "out"  # write_seven_scenes(root) writes root/chess
        common = ["data=sevenscenes", f"data.root={scene}"]
        if build:
            with pytest.MonkeyPatch.context() as mp:
                mp.setenv("RELOC_CACHE", str(base / "cache"))
                assert write_seven_scenes(base / "data", sequences={"seq-01": 10, "seq-02": 5}, train=(1,), test=(2,),
                                          size=(64, 48)) == scene
                assert train_dual_and_posenet(scene, out) == common
    return SimpleNamespace(base=base, scene=scene, out=out, common=common)
