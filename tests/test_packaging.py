"""The configs as package data, and the wheel: built from the checkout's files (those git does not ignore), it holds
every config, the sweep definitions and the analysis notebook; installed into a fresh virtual environment (its
dependencies taken from this one, the checkout nowhere on the path) it trains and evaluates ``experiment=smoke`` from
an empty folder, finds its sweeps by name and by folder, and runs its notebook on the result."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException

from reloc.common.paths import ANALYSIS_NOTEBOOK, CONF_DIR, SWEEPS_DIR

#: the module's fixtures build one wheel and train one run: keep its tests on one xdist worker under --dist loadgroup
pytestmark = pytest.mark.xdist_group("packaging")

REPO = Path(__file__).resolve().parents[1]


def run(cmd: list, cwd: Path, env: dict, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                          check=False)


def output(proc: subprocess.CompletedProcess) -> str:
    return proc.stdout[-4000:] + proc.stderr[-6000:]


def checkout_copy(dest: Path) -> Path:
    """The working tree's files that git does not ignore (tracked or not; links kept as links) copied to ``dest``:
    the checkout as a clone of it would hold it, without build outputs, caches or virtual environments."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                                capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of its files to build the wheel from")
    for name in dict.fromkeys(filter(None, listed.decode().split("\0"))):
        src, target = REPO / name, dest / name
        if not src.is_symlink() and not src.is_file():
            continue  # deleted in the working tree
        target.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            target.symlink_to(os.readlink(src))
        else:
            shutil.copy2(src, target)
    return dest


def test_the_checkout_links_to_the_package_data():
    assert CONF_DIR == Path(importlib.util.find_spec("reloc").origin).parent / "conf"
    assert (CONF_DIR / "train.yaml").is_file()
    assert (REPO / "conf").resolve() == CONF_DIR.resolve() and (REPO / "sweeps").resolve() == SWEEPS_DIR.resolve()
    assert ANALYSIS_NOTEBOOK.resolve() == (REPO / "notebooks" / "analysis.ipynb").resolve()


def test_the_sweeps_are_on_the_search_path_of_compositions_over_conf_only(tmp_path):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("lambda_grid", overrides=["experiment=smoke"], return_hydra_config=True)
    assert cfg.sweep.name == "lambda_grid" and cfg.hydra.sweeper.params["loss.color.beta"] == "50,250,1250"
    (tmp_path / "train.yaml").write_text("x: 1\n")  # another app's configs
    with initialize_config_dir(config_dir=str(tmp_path), version_base="1.3"):
        assert compose("train").x == 1
        with pytest.raises(MissingConfigException):
            compose("lambda_grid")


@pytest.fixture(scope="module")
def env(module_dir) -> dict:
    """The subprocesses' environment: no ``PYTHONPATH`` (nothing of the checkout), their own cache folder."""
    out = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return {**out, "RELOC_CACHE": str(module_dir / "cache"), "WANDB_MODE": "offline", "HYDRA_FULL_ERROR": "1"}


@pytest.fixture(scope="module")
def wheel(module_dir, env) -> SimpleNamespace:
    tree = checkout_copy(module_dir / "checkout")
    dist = module_dir / "dist"
    proc = run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                "--no-cache-dir", "-w", dist, tree], cwd=module_dir, env=env)
    assert proc.returncode == 0, output(proc)
    (path,) = dist.glob("reloc-*.whl")
    return SimpleNamespace(path=path, tree=tree)


@pytest.fixture(scope="module")
def venv(wheel, module_dir, env) -> SimpleNamespace:
    """A fresh virtual environment with the wheel installed and this environment's site-packages as a ``.pth`` path
    (the dependencies; its ``.pth`` files, the checkout's editable install among them, are not read from there)."""
    root = module_dir / "venv"
    proc = run([sys.executable, "-m", "venv", "--without-pip", root], cwd=module_dir, env=env)
    assert proc.returncode == 0, output(proc)
    python = root / "bin" / "python"
    site = Path(run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                    cwd=module_dir, env=env).stdout.strip())
    assert site.is_dir() and site.is_relative_to(root), site
    proc = run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--no-cache-dir", "--target", site,
                wheel.path], cwd=module_dir, env=env)
    assert proc.returncode == 0, output(proc)
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (site / "dependencies.pth").write_text("".join(f"{p}\n" for p in deps))
    return SimpleNamespace(python=python, site=site)


@pytest.fixture(scope="module")
def smoke(venv, module_dir, env) -> SimpleNamespace:
    """``python -m reloc.train experiment=smoke``, then ``python -m reloc.evaluate experiment=smoke``, in an empty
    folder with the installed wheel."""
    work = module_dir / "empty"
    work.mkdir()
    train = run([venv.python, "-m", "reloc.train", "experiment=smoke"], cwd=work, env=env, timeout=900)
    stage_metrics = None
    evaluate = None
    if train.returncode == 0:
        stage_metrics = json.loads((work / "outputs" / "smoke" / "finetune_all" / "metrics.json").read_text())
        evaluate = run([venv.python, "-m", "reloc.evaluate", "experiment=smoke"], cwd=work, env=env, timeout=600)
    return SimpleNamespace(work=work, train=train, evaluate=evaluate, stage_metrics=stage_metrics)


@pytest.mark.slow
def test_the_wheel_holds_the_configs_sweeps_and_notebook(wheel):
    names = set(zipfile.ZipFile(wheel.path).namelist())
    pkg = wheel.tree / "src" / "reloc"
    for folder in ("conf", "sweeps"):
        yamls = {f"reloc/{p.relative_to(pkg).as_posix()}" for p in (pkg / folder).rglob("*.yaml")}
        assert yamls and yamls <= names, sorted(yamls - names)
    assert {"reloc/conf/train.yaml", "reloc/conf/experiment/smoke.yaml", "reloc/sweeps/lambda_grid.yaml",
            "reloc/sweeps/README.md", "reloc/notebooks/analysis.ipynb", "hydra_plugins/reloc_configs/__init__.py",
            "reloc/train.py"} <= names
    # the notebook is the checkout's file itself (a link in the package folder), not the link
    notebook = zipfile.ZipFile(wheel.path).read("reloc/notebooks/analysis.ipynb")
    assert notebook == (wheel.tree / "notebooks" / "analysis.ipynb").read_bytes()
    # repository tools (benchmarks/, tests/, scripts/) and docs stay out
    assert {n.split("/")[0] for n in names if ".dist-info/" not in n} == {"reloc", "hydra_plugins"}


@pytest.mark.slow
def test_the_installed_wheel_is_what_runs(venv, env, module_dir):
    code = ("import json, sys, reloc, hydra_plugins.reloc_configs as plugin; from reloc.common import paths; "
            "print(json.dumps({'reloc': reloc.__file__, 'plugin': plugin.__file__, 'conf': str(paths.CONF_DIR), "
            "'sweeps': str(paths.SWEEPS_DIR), 'notebook': str(paths.ANALYSIS_NOTEBOOK), 'path': sys.path}))")
    proc = run([venv.python, "-c", code], cwd=module_dir, env=env)
    assert proc.returncode == 0, output(proc)
    where = json.loads(proc.stdout)
    for key in ("reloc", "plugin", "conf", "sweeps", "notebook"):
        assert Path(where[key]).is_relative_to(venv.site), (key, where[key])
    assert (Path(where["conf"]) / "train.yaml").is_file() and Path(where["notebook"]).is_file()
    assert not [p for p in where["path"] if p and Path(p).resolve().is_relative_to(REPO / "src")], where["path"]


@pytest.mark.slow
def test_the_installed_wheel_trains_and_evaluates_the_smoke_experiment_in_an_empty_folder(smoke, env):
    assert smoke.train.returncode == 0, output(smoke.train)
    exp = smoke.work / "outputs" / "smoke"
    for stage in ("separate", "finetune_fc", "finetune_all"):
        assert (exp / stage / "final.ckpt").is_file(), stage
    assert "dual-stream (stage 3)" in smoke.train.stdout
    assert (Path(env["RELOC_CACHE"]) / "rendered").is_dir()  # the benchmark rendered into the cache

    assert smoke.evaluate.returncode == 0, output(smoke.evaluate)
    metrics = json.loads((exp / "finetune_all" / "eval-test" / "metrics.json").read_text())
    assert metrics["checkpoint"] == str(exp / "finetune_all" / "final.ckpt")
    assert metrics["heads"] == smoke.stage_metrics["test"]  # the evaluation reproduces training's own
    assert "dual-stream (fused)" in smoke.evaluate.stdout
    assert [p.name for p in smoke.work.iterdir()] == ["outputs"]


@pytest.mark.slow
def test_the_installed_sweeps_are_found_by_name_and_by_folder(venv, env, module_dir):
    cwd = module_dir / "sweep-cwd"
    cwd.mkdir()
    proc = run([venv.python, "-m", "reloc.train", "--config-name", "lambda_grid", "experiment=smoke", "--cfg", "hydra",
                "--package", "hydra.sweeper"], cwd=cwd, env=env)
    assert proc.returncode == 0, output(proc)
    assert yaml.safe_load(proc.stdout)["params"] == {"loss.color.beta": "50,250,1250", "loss.depth.beta": "60,300,1500"}
    sweeps = venv.site / "reloc" / "sweeps"
    proc = run([venv.python, "-m", "reloc.train", "--config-dir", sweeps, "--config-name", "fusion", "experiment=smoke",
                "--cfg", "job", "--package", "sweep"], cwd=cwd, env=env)
    assert proc.returncode == 0, output(proc)
    assert yaml.safe_load(proc.stdout)["name"] == "fusion"
    assert list(cwd.iterdir()) == []


@pytest.mark.slow
def test_the_installed_analysis_notebook_runs_on_the_smoke_run(venv, smoke, env, module_dir):
    for needed in ("nbclient", "nbformat", "ipykernel"):
        if importlib.util.find_spec(needed) is None:
            pytest.skip(f"executing the notebook needs {needed} (the dev extras)")
    assert smoke.train.returncode == 0, output(smoke.train)
    out = module_dir / "analysis-executed.ipynb"
    proc = run([venv.python, "-m", "reloc.report.runs", "--execute", "--out", out, "outputs/smoke"], cwd=smoke.work,
               env=env, timeout=600)
    assert proc.returncode == 0, output(proc)
    assert f"{venv.site / 'reloc' / 'notebooks' / 'analysis.ipynb'} -> {out}" in proc.stdout
    cells = [c for c in json.loads(out.read_text())["cells"] if c["cell_type"] == "code"]
    assert cells and all(c["execution_count"] is not None for c in cells)
    assert not [o for c in cells for o in c["outputs"] if o["output_type"] == "error"]
