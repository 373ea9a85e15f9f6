"""Training learns: a short run on a few frames must fit them far better than the pose prior does.

The frames have random poses (positions within ±2 m, any orientation) and images that tell them apart under
any crop (a colour and a stripe pattern per frame, a tilted plane at a distance per frame), so the only way
to a low error is to learn each frame: a loss with a wrong sign or scale, a layer frozen that should
train, a stage that does not reach the network, or an augmentation that destroys the colour makes this
fail. The errors are measured on the training frames themselves (validation split = training split).
"""

import json

import numpy as np
import pytest
import torch

from conftest import compose_train
from fakedata import write_color, write_depth_png, write_seven_scenes
from reloc.common.geometry import mean_pose, pose_errors
from reloc.experiment.runner import train

pytestmark = pytest.mark.xdist_group("learning")

FRAMES = 8
BUDGET = [
    "stages.separate.max_steps=300", "stages.separate.val_every=300",
    "stages.finetune_fc.max_steps=150", "stages.finetune_fc.val_every=150",
    "stages.finetune_all.max_steps=60", "stages.finetune_all.val_every=60",
    "stages.single.max_steps=300", "stages.single.val_every=300",
    "evaluate_at_end=false", "data.val_split=train",
]  # fmt: skip


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("learn")
    scene = write_seven_scenes(root, sequences={"seq-01": FRAMES, "seq-02": 2}, train=(1,), test=(2,), size=(64, 48))
    v, u = np.mgrid[0:48, 0:64].astype(np.float64)
    for i in range(FRAMES):  # replace the noise images by ones a crop cannot confuse with another frame's
        hue = 2 * np.pi * i / FRAMES
        base = 127 + 90 * np.array([np.cos(hue), np.cos(hue + 2.1), np.cos(hue + 4.2)])
        stripes = 40 * np.sin(2 * np.pi * (u * np.cos(hue) + v * np.sin(hue)) / (6 + 2 * i))
        write_color(scene / "seq-01" / f"frame-{i:06d}.color.png", np.clip(base + stripes[..., None], 0, 255))
        depth_m = 1.0 + 0.3 * i + 0.01 * (i - FRAMES / 2) * (u - 32)
        write_depth_png(scene / "seq-01" / f"frame-{i:06d}.depth.png", np.round(depth_m * 1000))
    return scene


def prior_errors(scene) -> tuple[float, float]:
    """Median errors of predicting the mean training pose for every training frame (the untrained network)."""
    from reloc.data.readers import SevenScenes

    poses = torch.tensor(np.stack([f.pose for f in SevenScenes(scene, "train").frames]))
    mean, _, _ = mean_pose(poses)
    pos, ori = pose_errors(mean.expand_as(poses), poses)
    return float(pos.median()), float(ori.median())


def val(exp, stage: str) -> dict:
    return json.loads((exp / stage / "metrics.json").read_text())["val"]


def test_every_stage_fits_the_training_frames(scene, module_dir):
    """Position error at least halved, orientation error at least a third of the prior's, for every head."""
    pos0, ori0 = prior_errors(scene)
    assert pos0 > 1.0 and ori0 > 60  # the frames are far apart: a prior alone cannot fit them
    train(compose_train(["data=sevenscenes", f"data.root={scene}", *BUDGET, "+stage=all"], module_dir))
    exp = module_dir / "smoke"
    s1, s2, s3 = val(exp, "separate"), val(exp, "finetune_fc"), val(exp, "finetune_all")
    for head in ("color", "depth"):  # stage one trains both streams
        assert s1[f"val/{head}/median_position_m"] < pos0 / 2, (head, s1)
        assert s1[f"val/{head}/median_orientation_deg"] < ori0 / 3, (head, s1)
    # stage two trains the fusion layers on frozen streams, stage three everything: the fused head learns
    assert s2["val/median_position_m"] < pos0 / 2 and s2["val/median_orientation_deg"] < ori0 / 3, s2
    assert s3["val/median_position_m"] < pos0 / 2 and s3["val/median_orientation_deg"] < ori0 / 3, s3


def test_posenet_fits_the_training_frames(scene, module_dir):
    pos0, ori0 = prior_errors(scene)
    train(compose_train(["data=sevenscenes", f"data.root={scene}", *BUDGET, "model=posenet_rgb", "name=rgb"],
                        module_dir))
    s = val(module_dir / "rgb", "single")
    assert s["val/median_position_m"] < pos0 / 2 and s["val/median_orientation_deg"] < ori0 / 3, s
