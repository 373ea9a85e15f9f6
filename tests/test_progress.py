"""reloc.experiment.progress: the job's plan and time left, the log lines of a stage when the output is not a
terminal, the per-stage bar in a terminal, and both wired into a real (tiny) job."""

import logging
import re
from types import SimpleNamespace

import pytest

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.experiment.progress import (JobPlan, PlannedStage, StageProgressBar, StageProgressLog, format_seconds,
                                       stage_progress)
from reloc.experiment.runner import Runner, train

MAIN_JOB = [("separate", "separate", 200), ("finetune_fc", "finetune_fc", 300), ("finetune_all", "finetune_all", 60),
            ("baseline", "posenet_rgb", 260)]


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def fake_trainer(step, max_steps=200, **kw):
    return SimpleNamespace(global_step=step, max_steps=max_steps, sanity_checking=False,
                           state=SimpleNamespace(fn="fit"), callback_metrics=kw.get("metrics", {}))


def test_the_plan_places_each_stage_and_weights_the_steps_left():
    clock = FakeClock()
    plan = JobPlan(MAIN_JOB, clock=clock)
    assert [(s.label, s.steps, s.cost) for s in plan.stages] == [
        ("stage 1/3 separate", 200, 1.0), ("stage 2/3 finetune_fc", 300, 0.1), ("stage 3/3 finetune_all", 60, 1.0),
        ("baseline posenet_rgb", 260, 0.5)]
    assert plan.seconds_left("separate", 0) is None  # nothing timed yet
    plan.start("separate", 0)
    clock.t += 100.0
    # 1 s per weighted step so far; left: 100 of stage one, 300 x 0.1, 60, 260 x 0.5
    assert plan.seconds_left("separate", 100) == pytest.approx(100 + 30 + 60 + 130)
    plan.advance("separate", 200)
    plan.start("finetune_fc", 0)
    clock.t += 100.0 + 30.0  # 230 s for 200 + 300 x 0.1 weighted steps
    assert plan.seconds_left("finetune_fc", 300) == pytest.approx(1.0 * (60 + 130))
    resumed = JobPlan([("finetune_all", "finetune_all", 60)], clock=clock)
    resumed.start("finetune_all", 40)  # a resumed stage: its 40 earlier steps are not this process's time
    clock.t += 10.0
    assert resumed.seconds_left("finetune_all", 50) == pytest.approx(10.0)
    assert JobPlan.alone("single", 16).stages == [PlannedStage("single", "single", "1/1", 16, 0.5)]
    with pytest.raises(ValueError, match="distinct keys"):
        JobPlan([("separate", "separate", 2), ("separate", "separate", 2)])
    with pytest.raises(ValueError, match="steps >= 1"):
        JobPlan([("separate", "separate", 0)])
    with pytest.raises(KeyError, match="not in the job plan"):
        plan.stage("single")


def test_durations_read_as_a_person_says_them():
    assert [format_seconds(s) for s in (0, 45.4, 89, 90, 180, 3599, 3900)] == [
        "0 s", "45 s", "89 s", "2 min", "3 min", "1 h 00 min", "1 h 05 min"]
    with pytest.raises(ValueError, match="finite number of seconds"):
        format_seconds(float("nan"))


def test_log_lines_every_tenth_of_a_stage_with_the_jobs_time_left(caplog):
    clock = FakeClock()
    plan = JobPlan(MAIN_JOB[:3], clock=clock)
    cb = StageProgressLog(clock=clock)
    cb.attach(plan, "separate")  # the callback and the plan read one clock
    caplog.set_level(logging.INFO, logger="reloc.train")
    cb.on_train_start(fake_trainer(0), None)
    for step in range(1, 101):
        clock.t += 0.45
        cb.on_train_batch_end(fake_trainer(step), None, None, None, step - 1)
    cb.on_validation_end(fake_trainer(100, metrics={"val/median_position_m": 0.4123, "train/loss": 2.0,
                                                    "val/median_orientation_deg": 12.34}), None)
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "stage 1/3 separate: training 200 steps"
    steps = [int(m.group(1)) for ln in lines if (m := re.search(r"step (\d+)/200,", ln))]
    assert steps == [20, 40, 60, 80, 100]  # every 20 steps: a tenth of 200
    # 45 s for 100 steps: 0.45 s a step; left 100 + 300 x 0.1 + 60 weighted steps = 85.5 s
    assert lines[-2] == "stage 1/3 separate: step 100/200, 45 s elapsed, about 86 s left in the job"
    assert lines[-1] == ("stage 1/3 separate: validated at step 100: val/median_position_m 0.412, "
                         "val/median_orientation_deg 12.340")
    caplog.clear()
    cb.on_train_batch_end(fake_trainer(100), None, None, None, 100)  # the same step again (a skipped batch): no line
    cb.disable()  # what Lightning does on the ranks other than zero
    cb.on_train_batch_end(fake_trainer(120), None, None, None, 120)
    assert caplog.records == []
    cb.enable()
    cb.every = 7
    cb.on_train_batch_end(fake_trainer(199), None, None, None, 199)  # not a multiple of 7
    cb.on_train_batch_end(fake_trainer(200), None, None, None, 200)  # the last step always
    assert [r.getMessage().split(",")[0] for r in caplog.records] == ["stage 1/3 separate: step 200/200"]


def test_the_callback_suits_the_output():
    assert type(stage_progress(terminal=True)) is StageProgressBar
    assert stage_progress(terminal=True, refresh_rate=3).refresh_rate == 3
    lines = stage_progress(terminal=False, every=5)
    assert type(lines) is StageProgressLog and lines.every == 5 and lines.interval(200) == 5
    assert stage_progress(terminal=False).interval(60) == 6 and stage_progress(terminal=False).interval(4) == 1
    with pytest.raises(ValueError, match=r"progress_bar\.every: expected an integer >= 1"):
        stage_progress(terminal=False, every=0)
    with pytest.raises(ValueError, match=r"progress_bar\.refresh_rate: expected an integer >= 1"):
        stage_progress(terminal=True, refresh_rate=0)
    # a callback no runner attached shows its stage alone
    cb = StageProgressLog(clock=FakeClock())
    cb.on_train_start(fake_trainer(0, max_steps=16), None)
    assert cb.line(fake_trainer(4, max_steps=16)).startswith("stage 1/1 training: step 4/16, 0 s elapsed")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


TINY = ["stages.separate.max_steps=4", "stages.separate.val_every=4", "stages.finetune_fc.max_steps=4",
        "stages.finetune_fc.val_every=4", "stages.finetune_all.max_steps=2", "stages.finetune_all.val_every=2",
        "evaluate_at_end=false", "trainer.enable_progress_bar=true"]


def test_a_job_logs_each_stage_in_its_place_when_the_output_is_not_a_terminal(scene, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="reloc.train")
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}", *TINY, "baseline=posenet_rgb"], tmp_path)
    assert [(s.label, s.steps) for s in Runner(cfg).job_plan("all").stages] == [
        ("stage 1/3 separate", 4), ("stage 2/3 finetune_fc", 4), ("stage 3/3 finetune_all", 2),
        ("baseline posenet_rgb", 6)]
    train(cfg)  # pytest captures standard output: not a terminal
    lines = [r.getMessage() for r in caplog.records if r.name == "reloc.train"]
    for label, steps in (("stage 1/3 separate", 4), ("stage 2/3 finetune_fc", 4), ("stage 3/3 finetune_all", 2),
                         ("baseline posenet_rgb", 6)):
        assert f"{label}: training {steps} steps" in lines
        (last,) = [ln for ln in lines if ln.startswith(f"{label}: step {steps}/{steps}, ")]
        assert re.fullmatch(rf"{label}: step {steps}/{steps}, \d+ s elapsed, about \d+ s left in the job", last)
    assert lines.index("stage 1/3 separate: training 4 steps") < lines.index("baseline posenet_rgb: training 6 steps")
    assert any(ln.startswith("stage 3/3 finetune_all: validated at step 2: val/median_position_m ") for ln in lines)
    # stage three alone, its stages one and two there: one stage in this job
    assert [s.label for s in Runner(compose_train(["data=sevenscenes", f"data.root={scene}", *TINY, "baseline=null"],
                                                  tmp_path)).job_plan("finetune_all").stages] == [
        "stage 1/1 finetune_all"]


def test_a_terminal_gets_one_bar_per_stage(scene, tmp_path, capsys):
    cfg = compose_train(["data=sevenscenes", f"data.root={scene}", *TINY, "+stage=separate",
                         "+callbacks.progress_bar.terminal=true", "callbacks.progress_bar.refresh_rate=1"], tmp_path)
    train(cfg)
    out = capsys.readouterr().out
    bars = [seg for seg in re.split(r"[\r\n]", out) if seg.startswith("stage 1/1 separate")]
    assert bars, out[-2000:]
    assert "4/4" in bars[-1] and "job_left=" in bars[-1]  # the stage's steps, not an epoch's batches
    assert not any(seg.startswith("Epoch ") for seg in re.split(r"[\r\n]", out))
