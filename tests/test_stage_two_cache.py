"""Stage two validates and tests on its frozen streams' outputs computed once (FrozenStreamCache): the same poses,
bit for bit, as the full pass; Bayesian sampling (random crops) always runs the streams."""

import json

import pytest
import torch

from conftest import compose_train
from fakedata import write_seven_scenes
from reloc.data.datamodule import precomputed_encoding
from reloc.experiment.checkpoints import load_module
from reloc.experiment.runner import Runner
from reloc.experiment.stages.modules import FrozenStreamCache
from reloc.scoring.scorer import run_model

#: stage one validates once (at its last step), stage two twice; both evaluate the test split
BUDGET = ["stages.separate.max_steps=4", "stages.separate.val_every=4",
          "stages.finetune_fc.max_steps=4", "stages.finetune_fc.val_every=2"]  # fmt: skip
N_FRAMES = 12  # the test frames, which are also the validation frames (the scene has no validation split)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return write_seven_scenes(root, sequences={"seq-01": 12, "seq-02": 6, "seq-03": 6}, train=(1,), test=(2, 3),
                              size=(64, 48), conditions={"seq-03": "night"})


def cfg_for(scene, out):
    return compose_train(["data=sevenscenes", f"data.root={scene}", *BUDGET, "+stage=finetune_fc"], out)


def stage_two_files(exp):
    """What stage two wrote that its validation and test evaluation decide: metrics.json's val and test, the
    validation rows of metrics.csv, every head's predictions (floats written so that they read back exactly)."""
    stage = exp / "finetune_fc"
    metrics = json.loads((stage / "metrics.json").read_text())
    val_rows = [ln for ln in (stage / "metrics.csv").read_text().splitlines() if "val" in ln or ln[:1].isdigit()]
    preds = {p.name: p.read_text() for p in sorted((stage / "eval-test").glob("predictions*.csv"))}
    return metrics["val"], metrics["test"], val_rows, preds


@pytest.fixture(scope="module")
def cached_run(scene, module_dir):
    """Stages one and two in one job with the stream cache (the default): the runner and the experiment folder."""
    runner = Runner(cfg_for(scene, module_dir / "cached"))
    runner.run()
    return runner, module_dir / "cached" / "smoke"


def test_stage_two_scores_exactly_as_the_full_pass(scene, tmp_path, cached_run, monkeypatch):
    runner, exp = cached_run
    cache = runner.stream_cache
    # stage one's last validation (channels-last, as fit runs) and its test pass (default layout) fill it; stage two
    # serves both of its validations and its test pass from it: no stream ran on those frames in stage two
    assert cache.misses == 2 * N_FRAMES
    assert cache.hits == 2 * N_FRAMES + N_FRAMES
    assert len(cache) == 2 * N_FRAMES and len(cache.batches) == 2  # two settings: the two memory layouts
    cached = stage_two_files(exp)

    monkeypatch.setattr(FrozenStreamCache, "lookup", lambda self, setting, frames: None)  # every pass runs the streams
    full_runner = Runner(cfg_for(scene, tmp_path))
    full_runner.run()
    assert full_runner.stream_cache.hits == 0
    full = stage_two_files(tmp_path / "smoke")
    val, test, val_rows, preds = cached
    assert val and set(test) == {"color", "depth", "fused", "fused/refined"} and set(preds) == {
        "predictions.csv", "predictions-color.csv", "predictions-depth.csv", "predictions-fused.csv"}
    assert val == full[0]  # float equality of every validation median
    assert test == full[1]
    assert val_rows == full[2] and len(val_rows) >= 3  # the header and both validations
    assert preds == full[3]  # every frame's pose, error and activations to the last digit

    # stage three trains the streams: it gets no cache, and what stage two kept is dropped
    module = runner.build_module("finetune_all")
    assert module.stream_cache is None and len(cache) == 0 and cache.fingerprint is None


def count_stream_passes(module):
    calls = []
    hooks = [s.register_forward_hook(lambda *_: calls.append(1))
             for s in (module.model.color_stream, module.model.depth_stream)]
    return calls, hooks


def test_cached_poses_equal_the_full_pass_bit_for_bit_and_sampling_runs_the_streams(scene, cached_run):
    runner, exp = cached_run
    module = load_module(exp / "finetune_fc" / "final.ckpt")
    dm = Runner(cfg_for(scene, exp.parent)).dm
    dm.use_encoding(precomputed_encoding(module))
    loader = dm.test_dataloader()
    full = run_model(module, loader)  # no cache: the streams run on every frame
    module.stream_cache = cache = FrozenStreamCache()
    calls, hooks = count_stream_passes(module)
    first = run_model(module, loader)
    assert cache.misses == N_FRAMES and cache.hits == 0 and len(calls) == 2  # one pass of each stream, stored
    second = run_model(module, loader)
    assert cache.hits == N_FRAMES and len(calls) == 2  # served: no stream ran
    for res in (first, second):
        assert set(res.heads) == {"color", "depth", "fused"}
        for h in res.heads:
            for field in ("pose", "position_error_m", "orientation_error_deg"):
                assert torch.equal(torch.from_numpy(getattr(res.heads[h], field)),
                                   torch.from_numpy(getattr(full.heads[h], field))), (h, field)
        assert set(res.activations) == {"colour (concat)", "depth (concat)", "fused"}
        for k, v in res.activations.items():
            assert torch.equal(torch.from_numpy(v), torch.from_numpy(full.activations[k])), k

    # validation, in the channels-last layout fit runs in: a batch served from the cache has the full pass's outputs
    module.accelerate(channels_last=True)
    module.eval()
    batch = module.preprocess(next(iter(dm.val_dataloader())), train=False)
    module.on_validation_epoch_start()  # binds the cache to these weights, as Lightning does
    miss, hit = module.eval_outputs(batch), module.eval_outputs(batch)
    with torch.no_grad():
        ref = module.model(*module.net_inputs(batch))
    assert cache.hits == 2 * N_FRAMES and len(cache.batches) == 2  # the channels-last entries are their own
    for out in (miss, hit):
        for h, pose in module.head_poses(out).items():
            assert torch.equal(pose, module.head_poses(ref)[h]), h
        assert torch.equal(out["concat"], ref["concat"]) and torch.equal(out["fused_feat"], ref["fused_feat"])
    module._bind_stream_cache(False)
    module.accelerate(channels_last=False)

    # Bayesian sampling: random crops, dropout on: never served from the cache, the streams run every time
    hits, passes = cache.hits, len(calls)
    sampled = run_model(module, loader, samples=2)
    assert cache.hits == hits and len(calls) == passes + 2
    assert sampled.samples == 2 and not torch.equal(torch.from_numpy(sampled.heads["fused"].pose),
                                                    torch.from_numpy(full.heads["fused"].pose))

    # other stream weights are other outputs: the cache is emptied and the streams run again
    with torch.no_grad():
        next(module.model.depth_stream.parameters()).add_(1e-3)
    misses = cache.misses
    changed = run_model(module, loader)
    assert cache.misses == misses + N_FRAMES and cache.hits == hits and len(cache) == N_FRAMES
    assert not torch.equal(torch.from_numpy(changed.heads["depth"].pose), torch.from_numpy(full.heads["depth"].pose))
    for hook in hooks:
        hook.remove()
