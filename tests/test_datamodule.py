import json
import os

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from fakedata import write_seven_scenes, write_depth_png, write_tum, fake_depth
from reloc.data.cache import CachedFrames, resized_shape
from reloc.data.datamodule import RelocDataModule
from reloc.data.readers import SevenScenes


@pytest.fixture()
def scene(tmp_path):
    return write_seven_scenes(tmp_path / "data", sequences={"seq-01": 4, "seq-02": 3}, train=(1,), test=(2,),
                              size=(64, 48), conditions={"seq-02": "night"})


def test_resized_shape():
    assert resized_shape(480, 640, 256) == (256, 341)
    assert resized_shape(640, 480, 256) == (341, 256)
    assert resized_shape(48, 64, None) == (48, 64)


def test_cache_matches_reader_and_is_reused(scene, tmp_path):
    ds = SevenScenes(scene, "train")
    cache = CachedFrames(ds, tmp_path / "cache", short_side=24)
    assert len(cache) == 4
    s, raw = cache[1], ds[1]
    assert s["color"].dtype == torch.uint8 and s["color"].shape == (3, 24, 32)
    assert s["depth"].dtype == torch.float32 and s["depth"].shape == (1, 24, 32)
    # nearest-neighbour depth: every cached depth value exists in the source frame (0 stays 0)
    assert set(np.unique(s["depth"].numpy())) <= set(np.unique(raw["depth"].numpy()))
    # half-size: fx halves, cx follows the pixel-centre rule (cx + 0.5) / 2 - 0.5
    K0 = raw["K"]
    assert s["K"][0, 0].item() == pytest.approx(K0[0, 0].item() / 2)
    assert s["K"][0, 2].item() == pytest.approx((K0[0, 2].item() + 0.5) / 2 - 0.5)
    assert torch.equal(s["pose"], raw["pose"]) and s["path"] == raw["path"]
    # the second construction maps the same files instead of decoding again
    (folder,) = [p for p in (tmp_path / "cache").iterdir()]
    mtime = (folder / "color.u8").stat().st_mtime_ns
    again = CachedFrames(SevenScenes(scene, "train"), tmp_path / "cache", short_side=24)
    assert (folder / "color.u8").stat().st_mtime_ns == mtime
    assert torch.equal(again[2]["color"], cache[2]["color"])
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["n"] == 4 and meta["h"] == 24 and meta["w"] == 32


def test_cache_rebuilds_when_a_file_changes(scene, tmp_path):
    ds = SevenScenes(scene, "train")
    CachedFrames(ds, tmp_path / "cache", short_side=24)
    f = ds.frames[0].depth_path
    write_depth_png(f, fake_depth((64, 48), seed=99))
    os.utime(f, ns=(1, 1))
    CachedFrames(SevenScenes(scene, "train"), tmp_path / "cache", short_side=24)
    assert len([p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]) == 2


def test_failed_build_leaves_no_cache(scene, tmp_path, monkeypatch):
    ds = SevenScenes(scene, "train")
    calls = {"n": 0}
    real = type(ds).__getitem__

    def boom(self, i):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk on fire")
        return real(self, i)

    monkeypatch.setattr(type(ds), "__getitem__", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        CachedFrames(ds, tmp_path / "cache", short_side=24)
    assert list((tmp_path / "cache").iterdir()) == []


def test_datamodule_splits_and_batches(scene, tmp_path):
    dm = RelocDataModule(source="7scenes", root=str(scene), short_side=24, batch_size=2, eval_batch_size=3,
                         cache_dir=str(tmp_path / "cache"))
    dm.setup("fit")
    assert len(dm.dataset("train")) == 4
    assert len(dm.dataset("val")) == 3  # no ValSplit.txt: the test split
    batch = next(iter(dm.train_dataloader()))
    assert batch["color"].shape == (2, 3, 24, 32) and batch["K"].shape == (2, 3, 3)
    test = next(iter(dm.test_dataloader()))
    assert test["condition"] == ["night"] * 3
    assert dm.has_depth


def test_datamodule_uses_val_split_when_present(tmp_path):
    root = write_seven_scenes(tmp_path / "d", sequences={"seq-01": 2, "seq-02": 2, "seq-03": 3},
                              train=(1,), test=(2,), val=(3,))
    dm = RelocDataModule(source="7scenes", root=str(root), short_side=None, cache=False)
    assert len(dm.dataset("val")) == 3


def test_val_blocks_cut_a_validation_split_out_of_the_training_sequences(tmp_path, monkeypatch):
    """val_blocks {size 5, period 3, gap 1} on 30-frame training sequences: blocks 2 and 5 (frames 10-14, 25-29)
    are the validation split, frames 9, 15 and 24 (next to them) are dropped, the rest is the training split;
    per sequence, and never the test sequence."""
    root = write_seven_scenes(tmp_path / "d", sequences={"seq-01": 30, "seq-02": 4, "seq-03": 30}, train=(1, 3),
                              test=(2,), size=(32, 24))
    dm = RelocDataModule(source="7scenes", root=str(root), short_side=None, cache_dir=str(tmp_path / "cache"),
                         val_blocks={"size": 5, "period": 3, "gap": 1})
    import reloc.data.readers as readers

    built = []
    real_build = readers.build_dataset
    monkeypatch.setattr(readers, "build_dataset", lambda *a, **k: built.append(a[2]) or real_build(*a, **k))
    dm.setup("fit")
    assert built == ["train"]  # the training split is read once for both of its parts
    frames = {s: [(f.sequence, f.extra["frame"]) for f in dm.dataset(s).frames] for s in ("train", "val")}
    held = [*range(10, 15), *range(25, 30)]
    kept = [*range(0, 9), *range(16, 24)]
    assert frames["val"] == [(q, i) for q in ("seq-01", "seq-03") for i in held]
    assert frames["train"] == [(q, i) for q in ("seq-01", "seq-03") for i in kept]
    assert dm.val_from_train and not dm.val_is_test()
    sample = dm.dataset("val")[0]  # decoded (and cached) like any split
    assert sample["color"].shape == (3, 24, 32) and sample["sequence"] == "seq-01"
    # without val_blocks: the training split whole, validation on the test frames
    dm = RelocDataModule(source="7scenes", root=str(root), short_side=None, cache=False)
    assert len(dm.dataset("train")) == 60 and dm.val_is_test() and not dm.val_from_train
    # a ValSplit.txt (or val_split naming a split) wins over val_blocks
    with_val = write_seven_scenes(tmp_path / "v", sequences={"seq-01": 30, "seq-02": 4, "seq-03": 5}, train=(1,),
                                  test=(2,), val=(3,), size=(32, 24))
    dm = RelocDataModule(source="7scenes", root=str(with_val), short_side=None, cache=False,
                         val_blocks={"size": 5, "period": 3, "gap": 1})
    assert len(dm.dataset("train")) == 30 and len(dm.dataset("val")) == 5 and not dm.val_from_train
    dm = RelocDataModule(source="7scenes", root=str(root), short_side=None, cache=False, val_split="test",
                         val_blocks={"size": 5, "period": 3, "gap": 1})
    assert len(dm.dataset("train")) == 60 and dm.val_is_test()


def test_val_blocks_errors_name_the_key(tmp_path):
    root = write_seven_scenes(tmp_path / "d", sequences={"seq-01": 8, "seq-02": 2}, train=(1,), test=(2,),
                              size=(32, 24))
    with pytest.raises(ValueError, match=r"data\.val_blocks\.sz: unknown key"):
        RelocDataModule(source="7scenes", root=str(root), val_blocks={"sz": 5})
    with pytest.raises(ValueError, match=r"data\.val_blocks\.gap must be less than half"):
        RelocDataModule(source="7scenes", root=str(root), val_blocks={"size": 4, "gap": 2})
    dm = RelocDataModule(source="7scenes", root=str(root), short_side=None, cache=False,
                         val_blocks={"size": 5, "period": 3, "gap": 1})
    # 8 frames: blocks 0 and 1 only, none held out
    with pytest.raises(ValueError, match=r"data\.val_blocks=.*val split.*is empty.*'seq-01': 8"):
        dm.setup("fit")


def test_sevenscenes_config_cuts_validation_blocks_and_the_paper_does_not(tmp_path):
    from hydra import compose, initialize_config_dir

    from reloc.common.paths import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        seven = compose("train", overrides=["data=sevenscenes", "data.root=/x"])
        paper = compose("train", overrides=["data=sevenscenes", "data.root=/x", "experiment=paper"])
        rendered = compose("train")
    assert dict(seven.data.val_blocks) == {"size": 50, "period": 6, "gap": 5}
    assert paper.data.val_blocks is None and rendered.data.val_blocks is None


def test_datamodule_requires_root(tmp_path):
    with pytest.raises(ValueError, match="data.root is required"):
        RelocDataModule(source="7scenes").scene_root


# ------------------------------------------------------------------------- TUM: time blocks


def _tum_dm(root, tmp_path, **kw):
    return RelocDataModule(source="tum", root=str(root), short_side=None, batch_size=4,
                           cache_dir=str(tmp_path / "cache"), **kw)


def test_datamodule_tum_time_blocks_disjoint(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from reloc.common.paths import CONF_DIR

    root = write_tum(tmp_path / "data", n=50)
    # data=tum_blocks as reloc.train builds it, with 5-frame blocks (the default 20 needs >= 61 frames)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(overrides=["+data=tum_blocks", f"data.root={root}", "data.reader_kwargs.time_blocks.size=5",
                                 "data.reader_kwargs.time_blocks.gap=1", "data.short_side=null",
                                 f"data.cache_dir={tmp_path / 'cache'}"])
    dm = instantiate(cfg.data, _recursive_=False)
    dm.setup("fit")
    dm.setup("test")
    paths = {s: [f.color_path for f in dm.dataset(s).frames] for s in ("train", "val", "test")}
    assert len(paths["train"]) == 36 and len(paths["test"]) == 10
    assert not set(paths["train"]) & set(paths["test"])
    assert paths["val"] == paths["test"]  # val_split: auto → the held-out blocks
    assert {f.extra["time_block"] for f in dm.dataset("test").frames} == {3, 7}
    batch = next(iter(dm.test_dataloader()))
    assert batch["color"].shape == (10, 3, 48, 64) and set(batch["sequence"]) == {root.name}
    # val_split names another split of the same folder
    dm = _tum_dm(root, tmp_path, val_split="all", reader_kwargs={"time_blocks": {"size": 5, "period": 4, "gap": 1}})
    assert len(dm.dataset("val")) == 50


def test_datamodule_tum_needs_test_root_or_time_blocks(tmp_path):
    a = write_tum(tmp_path / "a", n=3)
    b = write_tum(tmp_path / "b", name="rgbd_dataset_freiburg1_desk", n=2)
    dm = _tum_dm(a, tmp_path, reader_kwargs={"max_dt": 0.02})
    with pytest.raises(ValueError, match=r"data\.test_root.*data\.reader_kwargs\.time_blocks"):
        dm.setup("fit")
    assert dm.datasets == {}  # the error comes before any frame is decoded
    with pytest.raises(ValueError, match=r"test split needs data\.test_root"):
        dm.dataset("test")
    assert len(dm.dataset("train")) == 3
    # separate sequence folders: each read whole, as before
    dm = _tum_dm(a, tmp_path, test_root=str(b))
    dm.setup("fit")
    assert len(dm.dataset("train")) == 3 and len(dm.dataset("val")) == 2 and len(dm.dataset("test")) == 2
    # time_blocks splits data.root; a separate test folder as well is an error
    dm = _tum_dm(a, tmp_path, test_root=str(b), reader_kwargs={"time_blocks": {"size": 1, "period": 2, "gap": 0}})
    with pytest.raises(ValueError, match=r"data\.test_root.*cannot be combined.*time_blocks"):
        dm.dataset("train")


# ------------------------------------------------------------------------- encode once


def test_cached_encoding_gives_the_network_inputs_of_encoding_on_the_fly(scene, tmp_path):
    """The encode-once arrays give the inputs of encoding every batch: same crops, the encoding within its
    uint16 step (1/131070 plus float32 rounding), colour and metric depth bit-identical; each spec has its
    own file, built once."""
    from reloc.data.transforms import BatchPreprocessor
    from reloc.data.encodings import EncodingSpec

    cache = CachedFrames(SevenScenes(scene, "all"), tmp_path / "cache", short_side=36)
    pre = BatchPreprocessor(crop_size=(28, 36), encoding="mnd", max_depth=6.0, normal_sigma=1.0,
                            color_aug={"p": 1.0, "gain": [0.5, 1.2], "noise_std": 0.02})
    raw = default_collate([cache[i] for i in range(len(cache))])
    cache.use_encoding(pre.encoding_spec)
    pre_encoded = default_collate([cache[i] for i in range(len(cache))])
    assert pre_encoded["depth_enc"].dtype == torch.uint16 and pre_encoded["depth_enc"].shape == (7, 3, 36, 48)
    assert pre_encoded["depth_enc_spec"] == ["mnd-max6-sigma1"] * 7
    for train in (False, True):
        torch.manual_seed(3)
        want = pre(raw, train=train)
        torch.manual_seed(3)
        got = pre(pre_encoded, train=train)
        assert sorted(got) == sorted(want) and "depth_enc_spec" not in got
        assert torch.equal(got["crop_box"], want["crop_box"]) and torch.equal(got["color"], want["color"])
        assert torch.equal(got["depth"], want["depth"]) and torch.equal(got["K"], want["K"])
        diff = (got["depth_enc"] - want["depth_enc"]).abs().max().item()
        assert diff <= 1e-5 and want["depth_enc"].abs().max() > 0.3  # a real encoding, reproduced
    files = sorted(p.name for p in cache.dir.glob("enc-*.u16"))
    assert files == ["enc-v1-mnd-max6-sigma1.u16"]
    stamp = (cache.dir / files[0]).stat().st_mtime_ns
    cache.use_encoding(EncodingSpec("mnd", 6.0, 1.0))  # the same spec again: read, not rebuilt
    assert (cache.dir / files[0]).stat().st_mtime_ns == stamp
    # other settings: never the old file; a model with other settings refuses a batch of another spec
    cache.use_encoding(EncodingSpec("mnd", 6.0, 0.0))
    assert len(list(cache.dir.glob("enc-*.u16"))) == 2
    other = default_collate([cache[i] for i in range(2)])
    with pytest.raises(ValueError, match=r"precomputed depth encoding is 'mnd-max6-sigma0', but this model encodes "
                                         r"'mnd-max6-sigma1'"):
        pre(other, train=False)
    cache.use_encoding(None)
    assert "depth_enc" not in cache[0]


@pytest.mark.parametrize("aug", [{"depth_aug": {"hole_p": 1.0, "hole_scale": [0.3, 0.4]}},
                                 {"occlude": {"p": 1.0, "scale": [0.3, 0.4], "depth": [0.5, 0.5]}}],
                         ids=["depth_aug", "occlude"])
def test_depth_faults_encode_the_corrupted_depth_not_the_cache(scene, tmp_path, aug):
    """With depth_aug or occlude in training the preprocessor encodes the corrupted depth itself (the cached
    encoding is of the intact frame); in evaluation it uses the cache."""
    from reloc.data.transforms import BatchPreprocessor

    cache = CachedFrames(SevenScenes(scene, "all"), tmp_path / "cache", short_side=36)
    pre = BatchPreprocessor(crop_size=(28, 36), encoding="mnd", **aug)
    raw = default_collate([cache[i] for i in range(4)])
    cache.use_encoding(pre.encoding_spec)
    pre_encoded = default_collate([cache[i] for i in range(4)])
    torch.manual_seed(1)
    want = pre(raw, train=True)
    torch.manual_seed(1)
    got = pre(pre_encoded, train=True)
    assert torch.equal(got["depth_enc"], want["depth_enc"])  # encoded here, from the same corrupted depth
    if "depth_aug" in aug:  # holes
        assert (want["depth"] == 0).float().mean() > (pre(raw, train=False)["depth"] == 0).float().mean()
    else:  # an occluder at 0.5 m, nearer than anything in the scene
        assert (want["depth"] == 0.5).float().mean() > 0.1 and not (pre(raw, train=False)["depth"] == 0.5).any()
        assert torch.equal(got["color"], want["color"])
    assert (pre(pre_encoded, train=False)["depth_enc"] - pre(raw, train=False)["depth_enc"]).abs().max() <= 1e-5


def test_data_module_precomputes_the_models_encoding(scene, tmp_path):
    from reloc.data.datamodule import RelocDataModule
    from reloc.data.encodings import EncodingSpec

    dm = RelocDataModule(source="7scenes", root=str(scene), short_side=36, batch_size=2, cache_dir=str(tmp_path / "c"))
    dm.use_encoding(EncodingSpec("normals", 10.0, 0.0))
    batch = next(iter(dm.test_dataloader()))
    assert batch["depth_enc"].shape == (2, 3, 36, 48) and batch["depth_enc_spec"][0] == "normals-max10-sigma0"
    dm.use_encoding(None)  # an RGB-only model: nothing precomputed, in every split already built
    assert "depth_enc" not in next(iter(dm.test_dataloader()))
