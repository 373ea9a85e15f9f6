"""Machinery shared by the training stages: on-device preprocessing, metrics, optimisers.

Every stage is its own LightningModule (``separate``, ``finetune_fc``, ``finetune_all``, and
``single`` for the PoseNet baselines) built from the same constructor arguments, so a stage's
checkpoint records exactly which model, encoding and loss it holds (``hparams``) and the next
stage can check it before loading.
"""

from __future__ import annotations

import inspect
import logging
import random
import time
import warnings
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities.warnings import PossibleUserWarning

from reloc.common.config import to_plain
from reloc.data.transforms import BatchPreprocessor
from reloc.data.encodings import CHANNELS, build_encoding
from reloc.common.geometry import normalize_pose, pose_errors
from reloc.common.errors import error_summary
from reloc.experiment.registry import STAGE_INFO, StageInfo
from reloc.experiment.stages.sampling import predict_batch

log = logging.getLogger(__name__)


def model_inputs(model_cfg: dict, encoding: dict) -> dict:
    """Resolve what a model consumes: the depth encoding it uses and its input channel counts.

    ``model_cfg["input"]`` for a PoseNet is ``rgb`` (3 channels), ``depth`` (the encoding's channels) or
    ``rgbd`` (early fusion: 3 + the encoding's channels; ``depth_encoding`` picks e.g. ``single`` → 4).
    A dual-stream model takes RGB in its colour stream and the encoding in its depth stream.
    """
    method = model_cfg.get("depth_encoding") or encoding["method"]
    kind = model_cfg["name"]
    if kind == "dual_stream":
        return {"encoding": method, "color_channels": 3, "depth_channels": CHANNELS[method]}
    if kind == "posenet":
        inp = model_cfg.get("input", "rgb")
        if inp == "rgb":
            return {"encoding": None, "in_channels": 3}
        if inp == "depth":
            return {"encoding": method, "in_channels": CHANNELS[method]}
        if inp == "rgbd":
            return {"encoding": method, "in_channels": 3 + CHANNELS[method]}
        raise ValueError(f"model.input: expected rgb, depth or rgbd, got {inp!r}")
    raise ValueError(f"model.name: expected posenet or dual_stream, got {kind!r}")


def depth_input(depth_enc: torch.Tensor) -> torch.Tensor:
    """Centre encoded depth ([0, 1]) for the network like normalised colour (invalid 0 → -2)."""
    return (depth_enc - 0.5) / 0.25


class PoseStage(L.LightningModule):
    """Base LightningModule of the stages.

    Args:
        model: the model config (``conf/model/*.yaml``).
        encoding: ``{method, max_depth}`` (``conf/encoding``).
        loss: the loss config (``conf/loss``).
        optimizer: a partial optimiser (``conf/optimizer``, ``_partial_: true``) or its config.
        scheduler: a partial LR scheduler or ``None``.
        crop: crop size taken on the device.
        lr_scale: multiplies the optimiser's learning rate (stage three: 0.1 with Adam; the paper's SGD: 0.8).
        short_side: the shorter image side the data were resized to before cropping (``data.short_side``);
            recorded in the checkpoint so that :class:`reloc.inference.relocalizer.Relocalizer` resizes raw frames alike.
        fail_on_nonfinite: NaN/Inf loss stops the run (True) or skips the batch (False, counted).
        augment: colour-only photometric augmentation in training (``conf/train.yaml`` ``augment``;
            :func:`reloc.data.transforms.build_color_aug`), or ``None``.
        depth_augment: depth-only sensor faults in training (``depth_augment``;
            :meth:`reloc.data.transforms.BatchPreprocessor.corrupt_depth`), or ``None``.
        occlude: something passing in front of the camera in training, in colour and depth at once (``occlude``;
            :meth:`reloc.data.transforms.BatchPreprocessor.occlude_frames`), or ``None``.
        crop_pose: a random crop's pose label is the centre camera turned towards the crop's centre (``crop_pose``
            of ``conf/train.yaml``; :class:`reloc.data.transforms.BatchPreprocessor`), and sampled crops' predictions
            are turned back before they are averaged.
    """

    stage_name = "base"
    #: the stage's row of :data:`reloc.experiment.registry.STAGE_INFO` (``class X(PoseStage, stage="name")``), which
    #: gives ``stage_name`` and ``report_heads``
    stage_info: StageInfo | None = None
    report_heads: tuple[str, ...] = ("pose",)

    def __init_subclass__(cls, stage: str | None = None, **kwargs):
        super().__init_subclass__(**kwargs)
        if stage is not None:
            cls.stage_info = STAGE_INFO[stage]
            cls.stage_name, cls.report_heads = stage, cls.stage_info.heads

    def __init__(
        self,
        model: dict,
        encoding: dict,
        loss: dict,
        optimizer: Any = None,
        scheduler: Any = None,
        crop: int = 224,
        lr_scale: float = 1.0,
        fail_on_nonfinite: bool = True,
        short_side: int | None = None,
        augment: Any = None,
        depth_augment: Any = None,
        crop_pose: bool = False,
        occlude: Any = None,
        stage: str | None = None,
    ):
        """``stage``: the stage name a checkpoint's hyper-parameters record (``load_from_checkpoint`` passes it
        back); it must be this class's."""
        super().__init__()
        if stage is not None and stage != self.stage_name:
            raise ValueError(f"hyper-parameters of stage {stage!r} given to the {self.stage_name!r} stage module")
        model, encoding, loss = to_plain(model), to_plain(encoding), to_plain(loss)
        augment, crop, depth_augment, occlude = to_plain(augment), to_plain(crop), to_plain(depth_augment), to_plain(occlude)
        self.save_hyperparameters({"model": model, "encoding": encoding, "loss": loss, "crop": crop,
                                   "lr_scale": lr_scale, "stage": self.stage_name,
                                   "short_side": None if short_side is None else int(short_side),
                                   "augment": augment, "depth_augment": depth_augment, "occlude": occlude,
                                   "crop_pose": bool(crop_pose)})
        self.inputs = model_inputs(model, encoding)
        spec = build_encoding(encoding, self.inputs["encoding"])
        self.preprocess = BatchPreprocessor(
            crop_size=crop,
            encoding=self.inputs["encoding"],
            max_depth=spec.max_depth,
            normal_sigma=spec.normal_sigma,
            color_aug=augment,
            depth_aug=depth_augment,
            crop_pose=crop_pose,
            occlude=occlude,
        )
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.lr_scale = float(lr_scale)
        self.fail_on_nonfinite = fail_on_nonfinite
        self.skipped_nonfinite = 0
        self._val_errors: dict[str, list] = {}

    #: network inputs (and the conv weights) in ``torch.channels_last`` memory format (:meth:`accelerate`)
    channels_last = False

    def accelerate(self, channels_last: bool = False, compile: bool = False) -> None:
        """Speed settings (``channels_last`` and ``compile`` of ``conf/train.yaml``): the network's weights and
        inputs in channels-last memory format (what tensor cores want under bf16 autocast, and what oneDNN's CPU
        convolutions run fastest on), or back in the default layout with ``channels_last=False``; and the network
        compiled in place (:meth:`torch.nn.Module.compile`: the checkpoint keys stay the same)."""
        self.channels_last = bool(channels_last)
        self.model.to(memory_format=torch.channels_last if self.channels_last else torch.contiguous_format)
        if compile:
            self.model.compile()

    def match_input_norm(self) -> None:
        """With pretrained weights, normalise colour as those weights expect (GoogLeNet: (x-0.5)/0.5)."""
        if not self.hparams.model.get("pretrained"):
            return
        net = self.model.color_stream if hasattr(self.model, "color_stream") else self.model
        norm = getattr(net.backbone, "imagenet_input_norm", None)
        if norm:
            self.preprocess.mean.copy_(torch.tensor(norm["mean"]))
            self.preprocess.std.copy_(torch.tensor(norm["std"]))

    def set_pose_prior(self, poses, orientation: bool = False) -> dict:
        """Standardise the position outputs (and with ``orientation`` the quaternion outputs) and start the
        quaternion biases at the training poses' statistics (:func:`reloc.models.regressors.set_pose_prior`);
        stored with the weights."""
        from reloc.models import set_pose_prior

        prior = set_pose_prior(self.model, poses, orientation=orientation)
        log.info("stage %s: pose prior from %d training poses: position mean %s m, scale %s m, mean quaternion %s, "
                 "quaternion scale %s", self.stage_name, len(poses), *(["%s" % [round(v, 3) for v in prior[k]]
                 for k in ("xyz_mean", "xyz_scale", "quaternion", "quaternion_scale")]))
        return prior

    def on_train_start(self) -> None:
        if self.trainer.world_size > 1:
            # every DDP rank was seeded alike (seed_everything): give each its own crop windows and dropout
            # masks, or all ranks would draw the same offsets for their different frames
            torch.manual_seed(torch.initial_seed() + self.global_rank)

    # -- data on the device ---------------------------------------------------------------
    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        if not isinstance(batch, dict) or "color" not in batch:
            return batch  # e.g. precomputed features of stage two
        if self._trainer is not None and self.trainer.predicting:
            return batch  # predict_step crops the raw frames itself (one or several crops per frame)
        train = bool(self.trainer.training) if self._trainer is not None else self.training
        return self.preprocess(batch, train=train)

    #: how :meth:`predict_step` samples (set by :func:`reloc.scoring.scorer.run_model`):
    #: crops per frame (0/1: the deterministic centre crop), dropout active when sampling, rows per network pass
    sampling: dict[str, Any] = {"samples": 0, "dropout": True, "max_rows": None}

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """Every head's pose for the frames of a raw batch (:func:`reloc.experiment.stages.sampling.predict_batch`,
        the sampling path of evaluation and of the Relocalizer), with the batch's ground truth and labels."""
        out = predict_batch(self, batch, **self.sampling)
        n = int(batch["color"].shape[0])
        out.update(pose=batch["pose"].detach().double().cpu() if "pose" in batch else None,
                   path=[str(p) for p in batch.get("path", [""] * n)],
                   sequence=[str(s) for s in batch.get("sequence", [""] * n)],
                   condition=[str(c) for c in batch.get("condition", ["normal"] * n)])
        return out

    def net_inputs(self, b: dict) -> tuple:
        """The model's positional inputs from a preprocessed batch."""
        if self.inputs.get("encoding") and "depth_enc" not in b:
            raise ValueError("the batch has no encoded depth; is the dataset RGB-only?")
        if self.hparams.model["name"] == "dual_stream":
            inputs = (b["color"], depth_input(b["depth_enc"]))
        else:
            inp = self.hparams.model.get("input", "rgb")
            if inp == "rgb":
                inputs = (b["color"],)
            elif inp == "depth":
                inputs = (depth_input(b["depth_enc"]),)
            else:
                inputs = (torch.cat([b["color"], depth_input(b["depth_enc"])], dim=1),)
        if self.channels_last:
            inputs = tuple(t.contiguous(memory_format=torch.channels_last) for t in inputs)
        return inputs

    # -- poses of the heads a stage reports ------------------------------------------------
    def head_poses(self, out: dict) -> dict[str, torch.Tensor]:
        """``{head: (B, 7) pose}`` for evaluation; overridden per stage."""
        return {"pose": out["pose"]}

    # -- training step --------------------------------------------------------------------
    def training_step(self, batch: dict, batch_idx: int):
        out = self.model(*self.net_inputs(batch))
        return self.optimise(out, batch["pose"], batch, batch_idx)

    def optimise(self, out: dict, gt: torch.Tensor, batch, batch_idx: int):
        """The loss of ``out`` against ``gt``, logged; ``None`` (batch skipped) when non-finite and allowed."""
        loss, parts = self.criterion(out, gt)
        if not self.check_loss(loss, batch, batch_idx):
            return None
        self.log("train/loss", loss, prog_bar=True)
        for k, v in parts.items():
            self.log(f"train/{k}", v)
        return loss

    def check_loss(self, loss: torch.Tensor, batch, batch_idx: int) -> bool:
        """True if finite; otherwise stop or count-and-skip according to ``fail_on_nonfinite``."""
        if torch.isfinite(loss):
            return True
        where = f"step {self.global_step}, batch {batch_idx}"
        paths = batch.get("path") if isinstance(batch, dict) else None
        if paths:
            where += f" (first frame: {paths[0]})"
        if self.fail_on_nonfinite:
            raise FloatingPointError(
                f"non-finite training loss ({loss.item()}) at {where}; set fail_on_nonfinite=false to skip such batches"
            )
        self.skipped_nonfinite += 1
        log.warning("skipping batch with non-finite loss at %s (%d skipped so far)", where, self.skipped_nonfinite)
        self.log("train/skipped_nonfinite", float(self.skipped_nonfinite))
        return False

    # -- validation -------------------------------------------------------------------------
    # (test-split evaluation, per condition, is reloc.scoring.scorer's, shared with `python -m reloc.evaluate`)
    def primary_head(self) -> str:
        """The head whose errors are logged as ``val/median_*`` (the others as ``val/<head>/median_*``): the
        registry's (stage one: ``mean``, the mean of its two streams)."""
        return self.stage_info.primary_head if self.stage_info is not None else "pose"

    def eval_outputs(self, b: dict) -> dict:
        """The network's output dict for a preprocessed batch of centre crops with dropout off: what validation
        and the deterministic prediction (:func:`reloc.experiment.stages.sampling.forward_samples`) run. Stages one
        and two serve the streams' part of a batch seen before from a
        :class:`~reloc.experiment.stages.modules.FrozenStreamCache`."""
        return self.model(*self.net_inputs(b))

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        out = self.eval_outputs(batch)
        gt = batch["pose"].float()
        index = self.frame_index(batch, gt.shape[0])
        for head, pose in self.head_poses(out).items():
            pos, ori = pose_errors(normalize_pose(pose.float()), gt)
            self._val_errors.setdefault(head, []).append((index, pos.detach(), ori.detach()))

    def on_validation_epoch_end(self) -> None:
        errors, self._val_errors = self._val_errors, {}
        #: ``{head: error_summary}`` over all validation frames (every rank holds the same), for subclasses
        self.val_summaries = self.val_error_summaries(errors)
        if self.trainer.world_size > 1:
            # the values below are already the same on every rank (gathered), so they are logged without a
            # reduction; Lightning's hint to reduce epoch-level metrics does not apply to them
            warnings.filterwarnings("ignore", message=r"It is recommended to use `self\.log\('val/",
                                    category=PossibleUserWarning)
        primary = self.primary_head()
        for head, s in self.val_summaries.items():
            prefix = "val" if head == primary else f"val/{head}"
            self.log(f"{prefix}/median_position_m", s["median_position_m"], sync_dist=False)
            self.log(f"{prefix}/median_orientation_deg", s["median_orientation_deg"], sync_dist=False)

    @staticmethod
    def frame_index(batch: dict, n: int) -> torch.Tensor:
        """The dataset index of each of the ``n`` frames of ``batch`` (``index``, int64 ``(n,)``); ``-1``
        for every frame when the batch has none."""
        index = batch.get("index")
        device = batch["pose"].device
        if index is None:
            return torch.full((n,), -1, dtype=torch.long, device=device)
        index = torch.as_tensor(index, device=device).long().reshape(-1)
        if index.numel() != n:
            raise ValueError(f"the batch's 'index' has {index.numel()} entries for {n} frames")
        return index

    def val_error_summaries(self, errors: dict[str, list]) -> dict[str, dict[str, float]]:
        """``{head: error_summary}`` of the per-frame errors collected by :meth:`validation_step`.

        Under DDP every rank validated its share of the frames: the errors of all ranks are gathered
        (``all_gather``) and the duplicates that Lightning's ``DistributedSampler`` adds to pad the last
        batches (the same dataset ``index`` twice) are dropped, so the medians are those of all validation
        frames, each counted once: the values a single process gets, on every rank.
        """
        if not errors:
            return {}
        heads = list(errors)
        index = torch.cat([i for i, _, _ in errors[heads[0]]])
        columns = []  # one row per frame: position and orientation error of each head
        for h in heads:
            columns += [torch.cat([p for _, p, _ in errors[h]]), torch.cat([o for _, _, o in errors[h]])]
        values = torch.stack(columns, dim=1)
        if self.trainer.world_size > 1:
            index, values = self._gather_rows(index, values)
            if bool((index < 0).any()):
                raise ValueError(
                    "validation under DDP needs each sample's dataset index (an integer 'index' in the sample "
                    "dict; reloc.data's readers and frame cache add it) to drop the frames Lightning's "
                    "DistributedSampler repeats to pad the last batch; these validation batches have none"
                )
            unique, inverse = torch.unique(index, return_inverse=True)
            rows = torch.arange(index.numel(), device=index.device)
            first = torch.full_like(unique, index.numel()).scatter_reduce(0, inverse, rows, reduce="amin")
            values = values[first]
        return {h: error_summary(values[:, 2 * k], values[:, 2 * k + 1]) for k, h in enumerate(heads)}

    def _gather_rows(self, index: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``index`` ``(n,)`` and ``values`` ``(n, C)`` of every rank, concatenated (ranks may hold different ``n``)."""
        counts = self.all_gather(torch.tensor([index.numel()], device=index.device)).reshape(-1)
        pad = int(counts.max()) - index.numel()
        index = torch.nn.functional.pad(index, (0, pad), value=-1)
        values = torch.nn.functional.pad(values, (0, 0, 0, pad))
        all_index, all_values = self.all_gather(index), self.all_gather(values)  # (W, m), (W, m, C)
        valid = torch.arange(all_index.shape[1], device=counts.device)[None, :] < counts[:, None]
        return all_index[valid], all_values[valid]

    # -- optimisation ---------------------------------------------------------------------
    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]

    def configure_optimizers(self):
        params = self.trainable_parameters()
        if not params:
            raise RuntimeError(f"stage {self.stage_name}: no trainable parameters")
        factory = self.optimizer_factory
        if factory is None:
            opt = torch.optim.Adam(params, lr=1e-4 * self.lr_scale)
        else:
            opt = factory(params)
            for g in opt.param_groups:
                g["lr"] = g["lr"] * self.lr_scale
                g["initial_lr"] = g["lr"]
        if self.scheduler_factory is None:
            return opt
        factory = self.scheduler_factory
        func = getattr(factory, "func", factory)
        if "total_steps" in inspect.signature(func).parameters:  # schedules that span the stage (reloc.experiment.stages.schedules)
            steps = self.trainer.max_steps if self._trainer is not None else -1
            if steps is None or steps < 1:
                raise ValueError(f"stage {self.stage_name}: scheduler {getattr(func, '__name__', func)} needs max_steps")
            sched = factory(opt, total_steps=steps)
        else:
            sched = factory(opt)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # -- checkpoint metadata --------------------------------------------------------------
    #: the resolved run config (set by reloc.train), recorded in every checkpoint: a resume compares it
    run_config: dict | None = None
    #: training seconds of this stage before a resume (from its checkpoint), and when this fit started
    train_time_before = 0.0
    _fit_t0: float | None = None

    def on_fit_start(self) -> None:
        self._fit_t0 = time.perf_counter()

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["reloc"] = {
            "format": 1,
            "stage": self.stage_name,
            "model": self.hparams.model,
            "encoding": self.hparams.encoding,
            "inputs": self.inputs,
            "crop": self.hparams.crop,
            "short_side": self.hparams.get("short_side"),
        }
        if self.run_config is not None:
            checkpoint["reloc"]["config"] = self.run_config
        if self._fit_t0 is not None:
            checkpoint["reloc"]["train_time_s"] = self.train_time_before + time.perf_counter() - self._fit_t0
        # the random state after this step (crop windows, augmentation, dropout): a resumed run draws on from here
        checkpoint["reloc"]["rng"] = rng_states()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Resuming (``trainer.fit(ckpt_path=...)``): the random state of the step the checkpoint was saved at."""
        rng = (checkpoint.get("reloc") or {}).get("rng")
        if rng and self._trainer is not None:  # not when load_from_checkpoint rebuilds a module for evaluation
            set_rng_states(rng)


def rng_states() -> dict:
    """torch's, CUDA's, NumPy's and Python's random states as tensors and numbers (what ``torch.load`` with
    ``weights_only=True``, as Lightning resumes, reads back)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, state, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": {"version": int(version), "state": torch.tensor(state, dtype=torch.int64),
                   "gauss_next": gauss_next},
    }


def set_rng_states(rng: dict) -> None:
    """Restore what :func:`rng_states` saved (CUDA only on a machine with as many GPUs)."""
    torch.set_rng_state(rng["torch"])
    cuda = rng.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
    n = rng["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = rng["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))
