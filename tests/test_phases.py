"""Where a job's time goes: the phase clock, the data module's rendering and caching phases, each stage's phases in
its metrics.json and the table reloc.train prints after its results."""

import json

import pytest
from omegaconf import OmegaConf

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.common.paths import CONF_DIR
from reloc.common.timing import PhaseClock
from reloc.data.datamodule import RelocDataModule
from reloc.experiment.runner import train
from reloc.experiment.summary import phase_rows, phase_table


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_phases_nest_without_counting_twice():
    t = FakeClock()
    clock = PhaseClock(clock=t)
    with clock.phase("training"):
        t.t += 3.0
        clock.start("validation")  # a callback's pair, inside training
        t.t += 2.0
        assert clock.running() == "validation" and clock.snapshot() == {"training": 3.0, "validation": 2.0}
        clock.stop("validation")
        t.t += 1.0
    assert clock.seconds == {"training": 4.0, "validation": 2.0} and clock.running() is None
    before = clock.snapshot()
    with clock.phase("test"):
        t.t += 5.0
        with clock.phase("frame_cache"):
            t.t += 0.5
    assert clock.since(before) == {"test": 5.0, "frame_cache": 0.5}
    with pytest.raises(RuntimeError, match="phase 'test' stopped while 'training' is the phase running"):
        clock.start("training")
        clock.stop("test")
    clock.stop("training")
    with pytest.raises(ZeroDivisionError):  # an error inside: the phases started in the block stop with it
        with clock.phase("training"):
            clock.start("validation")
            t.t += 1.0
            1 / 0
    assert clock.running() is None and clock.seconds["validation"] == 3.0
    with pytest.raises(ValueError, match="a phase needs a name"):
        clock.start("")


def synth_config():
    cfg = OmegaConf.load(CONF_DIR / "synth" / "default.yaml")
    cfg.pop("defaults")
    return OmegaConf.to_container(cfg)


def test_rendering_is_timed_apart_from_finding_the_rendered_benchmark(tmp_path, monkeypatch):
    import reloc.data.synth.benchmark as bench

    rendered = []

    def fake_ensure(cfg, root=None):  # what rendering leaves: the folder with its benchmark.json
        folder = bench.benchmark_folder(cfg, root)
        if not (folder / "benchmark.json").is_file():
            folder.mkdir(parents=True)
            (folder / "benchmark.json").write_text("{}")
            rendered.append(folder)
        return folder

    monkeypatch.setattr(bench, "ensure_benchmark", fake_ensure)
    first = RelocDataModule(source="rendered", synth=synth_config(), render_dir=str(tmp_path))
    assert first.scene_root == rendered[0] and rendered[0].parent == tmp_path
    assert set(first.clock.seconds) == {"render_benchmark"}
    again = RelocDataModule(source="rendered", synth=synth_config(), render_dir=str(tmp_path))
    assert again.scene_root == rendered[0] and len(rendered) == 1
    assert set(again.clock.seconds) == {"find_benchmark"}


def test_the_phase_table_shows_the_data_once_and_each_stage_in_order():
    results = {
        "separate": {"phases": {"render_benchmark": 20.0, "frame_cache": 4.0, "training": 40.0, "validation": 6.0,
                                "test": 4.0, "other": 1.0}},
        "finetune_fc": {"phases": {"frame_cache": 1.0, "stream_features": 5.0, "training": 2.0, "test": 2.0,
                                   "other": 1.0}},
        "finetune_all": {"reused": True, "phases": {"training": 99.0}},  # an earlier job's: not this one's time
        "baseline": {"baseline": "posenet_rgb", "phases": {"training": 12.0, "test": 2.0}},
    }
    assert phase_rows(results) == [
        ("rendering the benchmark", 20.0), ("reading and caching the frames", 5.0),
        ("stage 1 (separate): training", 40.0), ("stage 1 (separate): validation", 6.0),
        ("stage 1 (separate): test evaluation", 4.0), ("stage 1 (separate): set-up and files", 1.0),
        ("stage 2 (finetune_fc): frozen stream features", 5.0), ("stage 2 (finetune_fc): training", 2.0),
        ("stage 2 (finetune_fc): test evaluation", 2.0), ("stage 2 (finetune_fc): set-up and files", 1.0),
        ("baseline posenet_rgb: training", 12.0), ("baseline posenet_rgb: test evaluation", 2.0)]
    lines = phase_table(results).splitlines()
    assert lines[0].split() == ["phase", "seconds", "share"]
    assert lines[2].split() == ["rendering", "the", "benchmark", "20.0", "20%"]
    assert lines[-1].split() == ["total", "100.0", "100%"]
    assert len(lines) == 2 + 12 + 1
    assert phase_table({"separate": {"test": {}}}) == "(no phases timed)"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


BUDGET = ["stages.separate.max_steps=4", "stages.separate.val_every=2", "stages.finetune_fc.max_steps=4",
          "stages.finetune_fc.val_every=2", "stages.finetune_all.max_steps=2", "stages.finetune_all.val_every=2"]


def test_every_stage_records_its_phases_and_the_job_prints_them(scene, tmp_path, capsys):
    common = ["data=sevenscenes", f"data.root={scene}", *BUDGET, "baseline=posenet_rgb"]
    train(compose_train(common, tmp_path))
    exp = tmp_path / "smoke"
    stages = {s: json.loads((exp / s / "metrics.json").read_text())
              for s in ("separate", "finetune_fc", "finetune_all")}
    stages["baseline"] = json.loads((exp / "baseline-posenet_rgb" / "single" / "metrics.json").read_text())
    for name, m in stages.items():
        phases = m["phases"]
        assert all(v >= 0 for v in phases.values()) and phases["training"] > 0 and phases["test"] > 0, name
        # the phases cover the whole stage: at least the training time it records (fit and what came before)
        assert sum(phases.values()) >= m["train_time_s"] - 0.01, name
    # the frames are read and cached in the first stage (the test split at its evaluation), encoded once for all
    assert {"frame_cache", "depth_encoding"} <= set(stages["separate"]["phases"])
    assert "frame_cache" not in stages["finetune_fc"]["phases"]  # (depth_encoding: the cached encodings opened again)
    assert set(stages["finetune_fc"]["phases"]) - {"depth_encoding"} == {"stream_features", "training", "validation",
                                                                         "refine_setup", "test", "other"}
    assert stages["separate"]["phases"]["validation"] > 0 and stages["finetune_fc"]["phases"]["validation"] > 0
    out = capsys.readouterr().out
    table = out[out.index("Where the time went (phases of this job):\n"):].split("\n\n")[0].splitlines()
    names = [" ".join(ln.split()[:-2]) for ln in table[3:]]
    assert names[0] == "reading and caching the frames" and names[-1] == "total"
    assert "stage 2 (finetune_fc): frozen stream features" in names and "baseline posenet_rgb: training" in names

    # stage three again: stages one and two are reused, so only stage three's and the baseline's phases are this job's
    train(compose_train([*common, "+stage=finetune_all"], tmp_path))
    out = capsys.readouterr().out
    table = out[out.index("Where the time went (phases of this job):\n"):]
    assert "stage 3 (finetune_all): training" in table and "baseline posenet_rgb: training" in table
    assert "stage 1 (separate)" not in table and "stage 2 (finetune_fc)" not in table
