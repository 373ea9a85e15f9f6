"""The training stages of the paper (section IV), one LightningModule each.

- :class:`SeparateStage` (stage one): the colour and the depth stream trained at once, each with its
  own pose output and loss; the fusion layers exist but are frozen (they are not used).
- :class:`FinetuneFCStage` (stage two): the concatenation + fully connected fusion layers are trained
  on top of frozen streams (no gradient, batch-norm statistics frozen: the stream weights saved in its
  checkpoint are bit-identical to stage one's). Because the streams are frozen their features are
  computed once (``feature_crops`` random crops per training frame) and the fusion layers train on those;
  validation and the test evaluation take the streams' outputs of their frames from a
  :class:`FrozenStreamCache` (computed once, by stage one's last validation and its test evaluation when they
  ran in the same process, else by stage two's first pass) and run only the fusion layers.
- :class:`FinetuneAllStage` (stage three): everything trainable again at ``lr_scale`` (0.1 with Adam, the paper's SGD 0.8) times the
  base learning rate.
- :class:`SingleStage`: one network (the PoseNet baselines: RGB, early-fusion RGB-D, depth only).
"""

from __future__ import annotations

import hashlib
import logging

import torch
from torch import nn

from reloc.models.losses import build_dual_loss, build_loss
from reloc.models import build_model
from reloc.experiment.stages.base import PoseStage
from reloc.experiment.stages.sampling import run_batches

log = logging.getLogger(__name__)


#: model keys that only the dual-stream network has
DUAL_ONLY_KEYS = ("fusion", "fusion_dim", "fusion_dropout", "concat_dropout", "same_init", "fusion_init")
#: model.fusion_init → the blend of the (colour, depth) stream regressors the fusion layers start from
FUSION_INITS = {"random": None, "color": (1.0, 0.0), "mean": (0.5, 0.5)}


class FrozenStreamCache:
    """The streams' outputs of evaluation batches (one centre crop per frame, dropout off), computed once and
    served again while the streams' weights stay the same.

    An entry is one batch, keyed by its frames' ``path`` in order, under a *setting*: the memory layout, device,
    autocast and preprocessing of the pass (other settings are other arithmetic). It holds the batch's
    concatenated stream features at the fusion point (``concat``) and each stream's pose, exactly as the full
    pass computed them; a batch served from it runs only the fusion layers on those features, the same
    operations on the same numbers as the full pass, so its poses equal the full pass's bit for bit. A batch of
    other frames, or of the same frames in another composition, is a miss (and stored).

    The entries are valid for one set of stream weights: :meth:`bind` takes a fingerprint of both streams'
    parameters and buffers (:meth:`_DualStage.stream_fingerprint`) at the start of every validation and
    prediction epoch, and other weights empty the cache. So stage one's last validation and its test
    evaluation, whose weights stage two starts from and keeps frozen, fill it for stage two (``reloc.train``
    hands one cache to both); stage one's earlier validations are dropped when its weights change.
    """

    def __init__(self) -> None:
        self.fingerprint: str | None = None
        self.batches: dict[tuple, dict[tuple[str, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {}
        #: frames served from the cache, and frames whose streams ran and were stored
        self.hits = 0
        self.misses = 0

    def bind(self, fingerprint: str) -> None:
        """Serve the entries of the streams with this ``fingerprint``; the entries of other weights are dropped."""
        if fingerprint != self.fingerprint:
            self.batches.clear()
            self.fingerprint = fingerprint

    def clear(self) -> None:
        self.batches.clear()
        self.fingerprint = None

    def __len__(self) -> int:
        """The frames held (over all settings)."""
        return sum(len(k) for rows in self.batches.values() for k in rows)

    def lookup(self, setting: tuple, frames: tuple[str, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """``(concat, colour pose, depth pose)`` of the batch ``frames`` under ``setting``, or ``None``."""
        hit = self.batches.get(setting, {}).get(frames)
        if hit is not None:
            self.hits += len(frames)
        return hit

    def store(self, setting: tuple, frames: tuple[str, ...], concat: torch.Tensor, color: torch.Tensor,
              depth: torch.Tensor) -> None:
        self.batches.setdefault(setting, {})[frames] = (concat.detach(), color.detach(), depth.detach())
        self.misses += len(frames)


class _DualStage(PoseStage):
    """A stage holding the dual-stream network."""

    #: which loss terms train in this stage (DualStreamLoss terms)
    loss_terms: tuple[str, ...] = ("fused",)
    #: the cache that :meth:`eval_outputs` serves the streams' outputs from (set by ``reloc.train`` for stages one
    #: and two), or ``None``: every pass runs the streams
    stream_cache: FrozenStreamCache | None = None
    #: whether :attr:`stream_cache` is bound to this module's stream weights (during a validation or prediction
    #: epoch, when the weights cannot change)
    _cache_bound = False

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

    # -- the streams' outputs of evaluation frames, computed once (FrozenStreamCache) ----------------------
    def stream_fingerprint(self) -> str:
        """A hash of both streams' parameters and buffers (their values: the memory layout does not count)."""
        h = hashlib.blake2b(digest_size=16)
        for prefix, stream in (("color", self.model.color_stream), ("depth", self.model.depth_stream)):
            for name, t in stream.state_dict().items():
                t = t.detach().cpu().contiguous()
                h.update(f"{prefix}.{name}:{t.dtype}:{tuple(t.shape)};".encode())
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        return h.hexdigest()

    def _bind_stream_cache(self, bound: bool) -> None:
        self._cache_bound = bool(bound) and self.stream_cache is not None
        if self._cache_bound:
            self.stream_cache.bind(self.stream_fingerprint())
            pre = self.preprocess  # what the streams' inputs are made with: a part of the setting of every entry
            self._cache_setting = (self.channels_last, self.model.fusion_point, tuple(pre.crop_size),
                                   pre.encoding_spec.key if pre.encoding is not None else None,
                                   tuple(pre.mean.flatten().tolist()), tuple(pre.std.flatten().tolist()))

    def on_validation_epoch_start(self) -> None:
        self._bind_stream_cache(True)

    def on_validation_epoch_end(self) -> None:
        self._bind_stream_cache(False)
        super().on_validation_epoch_end()

    def on_predict_epoch_start(self) -> None:
        self._bind_stream_cache(True)

    def on_predict_epoch_end(self) -> None:
        self._bind_stream_cache(False)

    def _stream_cache_key(self, b: dict) -> tuple[tuple, tuple[str, ...]] | None:
        """``(setting, frames)`` of a preprocessed centre-crop batch for :attr:`stream_cache`, or ``None`` where the
        cache does not apply: none bound, streams in training mode, a compiled network, frames without a unique
        ``path``."""
        if not self._cache_bound or self.model.color_stream.training or self.model.depth_stream.training:
            return None
        if getattr(self.model, "_compiled_call_impl", None) is not None:  # compiled: the fusion alone is other code
            return None
        paths = b.get("path")
        n = int(b["color"].shape[0])
        if not isinstance(paths, (list, tuple)) or len(paths) != n or len(set(map(str, paths))) != n or "" in paths:
            return None
        device = b["color"].device
        setting = (*self._cache_setting, self.channels_last, str(device), torch.is_autocast_enabled(device.type),
                   str(torch.get_autocast_dtype(device.type)))
        return setting, tuple(map(str, paths))

    def eval_outputs(self, b: dict) -> dict:
        """The network's outputs for a preprocessed centre-crop batch (see :meth:`PoseStage.eval_outputs`); with a
        bound :attr:`stream_cache`, the streams' part of a batch seen before comes from it and only the fusion
        layers run (the keys the heads and the activations read: ``pose``, ``color``/``depth`` ``pose``,
        ``concat``, ``fused_feat``)."""
        key = self._stream_cache_key(b)
        if key is None:
            return super().eval_outputs(b)
        hit = self.stream_cache.lookup(*key)
        if hit is None:
            out = super().eval_outputs(b)
            self.stream_cache.store(*key, out["concat"], out["color"]["pose"], out["depth"]["pose"])
            return out
        concat, color, depth = hit
        pose, fused = self.model.fusion_forward(concat, return_features=True)
        return {"pose": pose, "color": {"pose": color}, "depth": {"pose": depth}, "concat": concat,
                "fused_feat": fused}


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

    def compute_features(self, loader, crops: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Stream features ``(N·crops, F)`` of ``crops`` random crops (one centre crop when ``crops <= 1``) of every
        frame of ``loader``, and their poses ``(N·crops, 7)``, on the CPU (the loop: :func:`run_batches`)."""
        def step(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
            b = self.preprocess(batch, train=crops > 1, n_crops=crops) if crops > 1 else self.preprocess(batch, train=False)
            return self.model.stream_features(*self.net_inputs(b)).cpu(), b["pose"].cpu()

        was_training = self.training
        self.eval()
        feats, poses = zip(*run_batches(step, loader, self.device))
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
