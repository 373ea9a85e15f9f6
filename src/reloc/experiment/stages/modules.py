"""The training stages of the paper (section IV), one LightningModule each.

- :class:`SeparateStage` (stage one): the colour and the depth stream trained at once, each with its
  own pose output and loss; the fusion layers exist but are frozen (they are not used).
- :class:`FinetuneFCStage` (stage two): the concatenation + fully connected fusion layers are trained
  on top of frozen streams (no gradient, batch-norm statistics frozen: the stream weights saved in its
  checkpoint are bit-identical to stage one's). Because the streams are frozen their features are
  computed once (``feature_crops`` random crops per training frame) and the fusion layers train on those.
- :class:`FinetuneAllStage` (stage three): everything trainable again at ``lr_scale`` (0.1 with Adam, the paper's SGD 0.8) times the
  base learning rate.
- :class:`SingleStage`: one network (the PoseNet baselines: RGB, early-fusion RGB-D, depth only).
"""

from __future__ import annotations

import logging

import torch
from torch import nn

from reloc.models.losses import build_dual_loss, build_loss
from reloc.models import build_model
from reloc.experiment.stages.base import PoseStage

log = logging.getLogger(__name__)


#: model keys that only the dual-stream network has
DUAL_ONLY_KEYS = ("fusion", "fusion_dim", "fusion_dropout", "concat_dropout", "same_init", "fusion_init")
#: model.fusion_init → the blend of the (colour, depth) stream regressors the fusion layers start from
FUSION_INITS = {"random": None, "color": (1.0, 0.0), "mean": (0.5, 0.5)}


class _DualStage(PoseStage):
    """A stage holding the dual-stream network."""

    #: which loss terms train in this stage (DualStreamLoss terms)
    loss_terms: tuple[str, ...] = ("fused",)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.hparams.model["name"] != "dual_stream":
            raise ValueError(f"stage {self.stage_name} trains the dual-stream model; got model.name={self.hparams.model['name']!r} "
                             "(PoseNet baselines use +stage=single)")
        self.model = build_model(self.hparams.model, color_channels=self.inputs["color_channels"],
                                 depth_channels=self.inputs["depth_channels"])
        self.match_input_norm()
        self.criterion = build_dual_loss(self.hparams.loss, self.loss_terms)

    def head_poses(self, out: dict) -> dict[str, torch.Tensor]:
        heads = {"color": out["color"]["pose"], "depth": out["depth"]["pose"]}
        if "fused" in self.report_heads:
            heads["fused"] = out["pose"]
        return heads


class SeparateStage(_DualStage, stage="separate"):
    loss_terms = ("color", "depth")

    def __init__(self, *args, same_init: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.model.fusion.requires_grad_(False)  # not part of stage one
        if same_init:
            copy_matching(self.model.color_stream, self.model.depth_stream)

    def on_validation_epoch_end(self) -> None:
        super().on_validation_epoch_end()
        s = self.val_summaries  # over all validation frames, the same on every rank (DDP: gathered)
        if "color" in s and "depth" in s:
            # the checkpoint monitor of stage one: the mean of the two streams' median errors
            for key in ("median_position_m", "median_orientation_deg"):
                self.log(f"val/{key}", (s["color"][key] + s["depth"][key]) / 2, sync_dist=False)


class FinetuneFCStage(_DualStage, stage="finetune_fc"):
    loss_terms = ("fused",)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # no gradients, and kept in eval mode by train(): dropout off, batch-norm statistics not updated
        self.model.freeze_streams(True)

    def init_fusion(self, kind: str) -> None:
        """Start the (untrained) fusion layers as ``model.fusion_init`` says: ``random`` (their own
        initialisation), ``color`` (exactly the colour stream's regressor) or ``mean`` (the mean of both
        streams' regressors); see :meth:`reloc.models.DualStream.warm_start_fusion`."""
        if kind not in FUSION_INITS:
            raise ValueError(f"model.fusion_init: expected one of {sorted(FUSION_INITS)}, got {kind!r}")
        if FUSION_INITS[kind] is not None:
            self.model.warm_start_fusion(FUSION_INITS[kind])
            log.info("stage %s: fusion layers start as the %s stream regressor%s", self.stage_name,
                     "colour" if kind == "color" else "mean of both", "" if kind == "color" else "s")

    def training_step(self, batch, batch_idx: int):
        if isinstance(batch, dict) and "color" in batch:  # images (features not precomputed)
            with torch.no_grad():
                feats = self.model.stream_features(*self.net_inputs(batch))
            gt = batch["pose"]
        else:  # precomputed (features, pose) pairs
            feats, gt = batch
        return self.optimise({"pose": self.model.fusion_forward(feats)}, gt, batch, batch_idx)

    @torch.no_grad()
    def compute_features(self, loader, crops: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Stream features of ``crops`` random crops of every frame of ``loader`` (on this module's device)."""
        was_training = self.training
        self.eval()
        feats, poses = [], []
        for batch in loader:
            batch = {k: (v.to(self.device) if torch.is_tensor(v) else v) for k, v in batch.items()}
            b = self.preprocess(batch, train=crops > 1, n_crops=crops) if crops > 1 else self.preprocess(batch, train=False)
            feats.append(self.model.stream_features(*self.net_inputs(b)).cpu())
            poses.append(b["pose"].cpu())
        self.train(was_training)
        return torch.cat(feats), torch.cat(poses)


class FinetuneAllStage(_DualStage, stage="finetune_all"):
    """Stage three: everything trains. ``freeze_bn`` (``stages.finetune_all.freeze_bn``, default off) keeps every
    batch-norm layer in eval mode while training: its statistics stay those stage two ran with (the weights
    and biases of the layers still train)."""

    loss_terms = ("fused",)

    def __init__(self, *args, freeze_bn: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.freeze_bn = bool(freeze_bn)
        if self.freeze_bn:  # Lightning keeps each module's mode as it finds it (it calls no train())
            self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if mode and getattr(self, "freeze_bn", False):
            for m in self.model.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self


class SingleStage(PoseStage, stage="single"):
    """A single network trained on its own (PoseNet RGB, RGB+depth early fusion, depth only)."""


    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.hparams.model["name"] != "posenet":
            raise ValueError(f"+stage=single trains a PoseNet model; got model.name={self.hparams.model['name']!r}")
        # dual-stream-only keys (an experiment such as smoke may set them for both kinds of model) do not
        # apply to a single network
        cfg = {k: v for k, v in self.hparams.model.items() if k not in DUAL_ONLY_KEYS}
        self.model = build_model(cfg, in_channels=self.inputs["in_channels"])
        self.match_input_norm()
        stream = "depth" if self.hparams.model.get("input") == "depth" else "color"
        self.criterion = build_loss(self.hparams.loss, stream)


def copy_matching(src: nn.Module, dst: nn.Module) -> int:
    """Copy every tensor of ``src``'s state dict into ``dst`` where name and shape match; returns the count.

    Used so that both streams start from the same initial weights (the paper initialises both from
    the same pretrained network); a first convolution with another channel count keeps its own init.
    """
    dst_state = dst.state_dict()
    same = {k: v for k, v in src.state_dict().items() if k in dst_state and dst_state[k].shape == v.shape}
    dst.load_state_dict(same, strict=False)
    return len(same)


#: the stage classes by name, in the order of :data:`reloc.experiment.registry.STAGE_NAMES`
STAGES: dict[str, type[PoseStage]] = {
    cls.stage_name: cls for cls in (SeparateStage, FinetuneFCStage, FinetuneAllStage, SingleStage)
}
