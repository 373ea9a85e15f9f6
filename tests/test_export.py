"""reloc.export: TorchScript and ONNX (onnxruntime) give the PyTorch network's poses; export.json; the CLI.

Checkpoints are written here from freshly built stage modules (tiny backbones; the module's own
``on_save_checkpoint`` metadata), so nothing is trained. The reference poses are the network's raw
output normalised with numpy; the exported models are run on random inputs of batch sizes other
than the traced one.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import lightning
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from fakedata import fake_color, fake_depth, seven_scenes_K
from reloc.experiment.checkpoints import CheckpointError
from reloc.inference.deploy import ExportError, export_checkpoint, export_module
from reloc.common.paths import CONF_DIR
from reloc.inference.relocalizer import Relocalizer
from reloc.experiment.stages.modules import STAGES

CROP, SHORT = 48, 56


def conf(group: str, name: str) -> dict:
    return OmegaConf.to_container(OmegaConf.load(CONF_DIR / group / f"{name}.yaml"))


def make_checkpoint(path: Path, stage: str, model: str, encoding: str = "mnd", backbone: str = "tiny",
                    crop: int = CROP, short_side: int | None = SHORT, seed: int = 0) -> Path:
    """A reloc checkpoint of an untrained ``stage`` module, its pose layers scaled up so the poses vary."""
    torch.manual_seed(seed)
    mcfg = {**conf("model", model), "backbone": backbone, "pretrained": None}
    if model == "dual_stream":
        mcfg["fusion_dim"] = 512 if backbone == "tiny" else 4096
    module = STAGES[stage](model=mcfg, encoding=conf("encoding", encoding), loss=conf("loss", "euclidean"),
                           crop=crop, short_side=short_side)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith(("xyz.weight", "wpqr.weight")):
                p.mul_(20.0)  # N(0, 0.01) at initialisation: poses would hardly depend on the input
    ckpt = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__}  # as Lightning's own checkpoints
    module.on_save_checkpoint(ckpt)  # the "reloc" metadata training writes
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ckpt, path)
    return path


@pytest.fixture(scope="module")
def ckpts(module_dir):
    base = module_dir
    return {
        "dual": make_checkpoint(base / "dual" / "final.ckpt", "finetune_all", "dual_stream"),
        "separate": make_checkpoint(base / "separate" / "final.ckpt", "separate", "dual_stream", seed=1),
        "rgb": make_checkpoint(base / "rgb" / "final.ckpt", "single", "posenet_rgb", seed=2),
        "rgbd": make_checkpoint(base / "rgbd" / "final.ckpt", "single", "posenet_rgbd_single", seed=3),
    }


@functools.lru_cache(maxsize=8)
def loaded(ckpt: Path):
    from reloc.experiment.checkpoints import load_module

    return load_module(ckpt).eval()


def reference(ckpt: Path, inputs: list[torch.Tensor], head: str) -> np.ndarray:
    """The network's raw pose of ``head``, normalised here with numpy (unit quaternion, qw >= 0)."""
    module = loaded(ckpt)
    with torch.no_grad():
        out = module.model(*inputs)
    raw = (out["pose"] if head in ("fused", "pose") else out[head]["pose"]).double().numpy()
    q = raw[:, 3:] / np.linalg.norm(raw[:, 3:], axis=1, keepdims=True)
    return np.concatenate([raw[:, :3], q * np.where(q[:, :1] < 0, -1.0, 1.0)], axis=1)


def random_inputs(info: dict, batch: int, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, *s["shape"][1:], generator=g) for s in info["inputs"]]


def load_ts(path: Path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return torch.jit.load(str(path))


# ------------------------------------------------------------------------------------------- TorchScript


@pytest.mark.parametrize("kind, head, names, channels", [
    ("dual", "fused", ["color", "depth"], [3, 3]),
    ("separate", "depth", ["color", "depth"], [3, 3]),
    ("rgb", "pose", ["color"], [3]),
    ("rgbd", "pose", ["rgbd"], [4]),
])  # fmt: skip
def test_torchscript_gives_the_networks_poses(ckpts, tmp_path, kind, head, names, channels):
    info = export_checkpoint(ckpts[kind], tmp_path, formats=["torchscript"], head=head if kind == "separate" else None)
    assert info["head"] == head and info["files"] == {"torchscript": "model.ts"}
    assert [s["name"] for s in info["inputs"]] == names
    assert [s["shape"] for s in info["inputs"]] == [["batch", c, CROP, CROP] for c in channels]
    assert json.loads((tmp_path / "export.json").read_text()) == info
    assert info["check"]["network"]["batch"] == 3 and info["check"]["network"]["max_abs_diff"]["torchscript"] <= 1e-4
    ts = load_ts(tmp_path / "model.ts")
    for batch in (3, 1):  # traced with batch 2
        x = random_inputs(info, batch, seed=batch)
        with torch.no_grad():
            got = ts(*x).double().numpy()
        ref = reference(ckpts[kind], x, head)
        assert got.shape == (batch, 7)
        np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
        assert np.abs(ref - ref[:1]).max() > 1e-3 or batch == 1  # the inputs change the poses
    assert not [p.name for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_export_json_describes_the_preprocessing(ckpts, tmp_path):
    info = export_checkpoint(ckpts["dual"], tmp_path, formats=["torchscript"], check=False)
    assert info["crop"] == [CROP, CROP] and info["short_side"] == SHORT and info["stage"] == "finetune_all"
    assert info["encoding"] == {"method": "mnd", "max_depth": 10.0, "normal_sigma": 1.0}
    np.testing.assert_allclose(info["normalisation"]["color"]["mean"], [0.485, 0.456, 0.406], rtol=1e-6)
    np.testing.assert_allclose(info["normalisation"]["color"]["std"], [0.229, 0.224, 0.225], rtol=1e-6)
    assert info["normalisation"]["depth"] == {"mean": 0.5, "std": 0.25}
    text = " ".join(info["preprocessing"])
    assert f"short side is {SHORT} px" in text and "'mnd'" in text and f"centre {CROP}x{CROP} crop" in text
    assert info["outputs"][0]["shape"] == ["batch", 7] and info["check"] is None
    # the default folder next to the checkpoint
    default = export_checkpoint(ckpts["rgb"], formats=["torchscript"], check=False)
    assert (ckpts["rgb"].parent / "export" / "model.ts").is_file() and default["checkpoint"] == str(ckpts["rgb"])


# -------------------------------------------------------------------------------------------------- ONNX


def test_onnx_default_exporter_with_a_dynamic_batch(ckpts, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    info = export_checkpoint(ckpts["dual"], tmp_path, formats=["onnx"])
    assert info["onnx"]["opset"] >= 17 and info["onnx"]["exporter"] in ("dynamo", "legacy")
    sess = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["color", "depth"]
    for batch in (3, 1):
        x = random_inputs(info, batch, seed=10 + batch)
        got = sess.run(["pose"], {"color": x[0].numpy(), "depth": x[1].numpy()})[0]
        np.testing.assert_allclose(got, reference(ckpts["dual"], x, "fused"), atol=1e-4, rtol=0)


def test_onnx_legacy_exporter_rgbd(ckpts, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    info = export_checkpoint(ckpts["rgbd"], tmp_path, formats=["onnx"], exporter="legacy", batch_size=3, opset=17)
    assert info["onnx"] == {**info["onnx"], "exporter": "legacy", "opset": 17}
    assert info["check"]["network"]["batch"] == 4
    sess = ort.InferenceSession(str(tmp_path / "model.onnx"), providers=["CPUExecutionProvider"])
    x = random_inputs(info, 5, seed=5)
    np.testing.assert_allclose(sess.run(["pose"], {"rgbd": x[0].numpy()})[0], reference(ckpts["rgbd"], x, "pose"),
                               atol=1e-4, rtol=0)


def test_pipeline_export_matches_the_relocalizer(ckpts, tmp_path):
    """frame_size: encoding + crop + network traced for one frame size give the Relocalizer's poses."""
    W, H = 64, 48
    formats = ["torchscript"]
    try:
        import onnxruntime as ort

        formats.append("onnx")
    except ImportError:
        pass
    info = export_checkpoint(ckpts["dual"], tmp_path, formats=formats, frame_size=[H, W], exporter="legacy")
    pipe = info["pipeline"]
    assert pipe["resized"] == [SHORT, round(W * SHORT / H)] and pipe["batch"] == 1
    reloc = Relocalizer.from_checkpoint(ckpts["dual"], device="cpu")
    ts = load_ts(tmp_path / "pipeline.ts")
    for seed in range(2):
        depth = fake_depth((W, H), seed).astype(np.float32)
        depth[depth == 65535] = 0
        batch, _ = reloc.prepare(fake_color((W, H), seed), depth / 1000, seven_scenes_K((W, H)))
        expected = reloc.predict(fake_color((W, H), seed), depth / 1000, seven_scenes_K((W, H))).pose
        with torch.no_grad():
            got = ts(batch["color"], batch["depth"], batch["K"]).double().numpy()[0]
        np.testing.assert_allclose(got, expected, atol=1e-4, rtol=0)
        if "onnx" in formats:
            sess = ort.InferenceSession(str(tmp_path / "pipeline.onnx"), providers=["CPUExecutionProvider"])
            feed = {k: batch[k].numpy() for k in ("color", "depth", "K")}
            got = sess.run(["pose"], {i.name: feed[i.name] for i in sess.get_inputs()})[0][0]
            np.testing.assert_allclose(got, expected, atol=1e-4, rtol=0)


@pytest.mark.slow
def test_real_default_dual_stream_export(tmp_path):
    """The CPU default's network (two ImageNet EfficientNet-Lite0 streams, fusion 4096) at its crop, both
    formats, checked (the TensorFlow-style padding of its stride-2 convolutions must trace)."""
    torch.manual_seed(0)
    mcfg = conf("model", "dual_stream")
    module = STAGES["finetune_all"](model=mcfg, encoding=conf("encoding", "mnd"), loss=conf("loss", "euclidean"),
                                    crop=[96, 128], short_side=112)
    formats = ["torchscript", "onnx"]
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        formats = ["torchscript"]
    t0 = time.perf_counter()
    info = export_module(module, tmp_path / "out", short_side=112, formats=formats, exporter="legacy")
    diffs = info["check"]["network"]["max_abs_diff"]
    assert set(diffs) == set(formats) and max(diffs.values()) <= 1e-4
    assert info["backbone"] == "efficientnet_lite0" and info["inputs"][0]["shape"] == ["batch", 3, 96, 128]
    print(f"efficientnet_lite0 dual-stream export + check: {time.perf_counter() - t0:.1f}s")


# --------------------------------------------------------------------------------------- bad input, CLI


def test_bad_export_requests(ckpts, tmp_path):
    from reloc.experiment.checkpoints import load_module

    module = load_module(ckpts["separate"])
    with pytest.raises(ValueError, match=r"head='fused'.*reports color, depth"):
        export_module(module, tmp_path, head="fused")
    with pytest.raises(ValueError, match=r"formats=\['tflite'\]"):
        export_module(module, tmp_path, formats=["tflite"])
    with pytest.raises(ValueError, match=r"onnx.opset=13: expected an ONNX opset >= 17"):
        export_module(module, tmp_path, formats=["onnx"], opset=13)
    with pytest.raises(ValueError, match=r"onnx.exporter='tf'"):
        export_module(module, tmp_path, formats=["onnx"], exporter="tf")
    with pytest.raises(ValueError, match=r"frame_size=\[2, 3\]: expected \[H, W\] of the camera's frames"):
        export_module(module, tmp_path, frame_size=[2, 3], short_side=SHORT, formats=["torchscript"])
    module.hparams["short_side"] = None  # a checkpoint written before short_side was recorded
    with pytest.raises(ValueError, match="frame_size= .*does not record: pass short_side="):
        export_module(module, tmp_path, frame_size=[48, 64], formats=["torchscript"])
    junk = tmp_path / "junk.ckpt"
    junk.write_text("no")
    with pytest.raises(CheckpointError, match="junk.ckpt: not a readable PyTorch checkpoint"):
        export_checkpoint(junk, tmp_path / "x")
    assert issubclass(ExportError, RuntimeError)


def test_cli_writes_the_export_folder(ckpts, tmp_path, monkeypatch, capsys):
    """``python -m reloc.export`` (its Hydra main, run in this process)."""
    from reloc.export import main

    out = tmp_path / "cli"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["reloc.export", "experiment=smoke", f"ckpt_path={ckpts['rgb']}", f"out_dir={out}",
                                      "formats=[torchscript]", "batch_size=3"])
    main()
    printed = capsys.readouterr().out
    assert f"Exported {ckpts['rgb']} (pose head; inputs color ('batch', 3, 48, 48)) -> {out}" in printed
    info = json.loads((out / "export.json").read_text())
    assert info["trace_batch"] == 3 and info["checkpoint"] == str(ckpts["rgb"])
    x = random_inputs(info, 2, seed=0)
    with torch.no_grad():
        np.testing.assert_allclose(load_ts(out / "model.ts")(*x).double().numpy(), reference(ckpts["rgb"], x, "pose"),
                                   atol=1e-4, rtol=0)
    assert not (tmp_path / "outputs").exists()


def test_channels_last_gives_the_same_poses(tmp_path):
    """``channels_last`` (the GPU path's memory format) changes the layout of the weights and the inputs,
    not the network: the poses of a dual-stream module agree with the default layout."""
    from reloc.inference.relocalizer import Relocalizer

    path = make_checkpoint(tmp_path / "final.ckpt", "finetune_all", "dual_stream")
    ref = Relocalizer.from_checkpoint(path, device="cpu", backend="eager")
    fast = Relocalizer.from_checkpoint(path, device="cpu", backend="eager")
    fast.module.accelerate(channels_last=True)
    conv = next(m for m in fast.module.model.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    color = fake_color((64, 56), seed=1)
    raw = fake_depth((64, 56), seed=1)
    depth = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000.0
    K = seven_scenes_K((64, 56))
    batch, _ = fast.prepare(color, depth, K)
    inputs = fast.module.net_inputs(fast.module.preprocess(batch, train=False))
    assert all(t.is_contiguous(memory_format=torch.channels_last) for t in inputs)
    np.testing.assert_allclose(fast.predict(color, depth, K).pose, ref.predict(color, depth, K).pose, atol=1e-5)
