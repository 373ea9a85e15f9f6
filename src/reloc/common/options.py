"""Typed options of the apps, in Hydra's ConfigStore: ``reloc.train``'s own keys, and those of evaluate, predict, export, reproduce and map.

:class:`TrainConfig` types the top-level keys of ``conf/train.yaml`` that are no group instantiated by ``_target_``
(``train_schema``, first in its defaults list; every value comes from the YAML, which documents it): a mistyped
key or a value of the wrong type stops at composition naming the key. The other apps' options subclass it
(``evaluate_options``, ...) and sit after ``train`` in their app's defaults list (a typed root refuses keys merged
into it that its class lacks), so their fields are top-level keys of the composed config with their types and
defaults: ``split=7`` or ``bayesian.samples=abc`` stops at composition naming the key, and the library reads
``cfg.split`` with no default of its own. ``python -m reloc.evaluate --cfg job`` prints them with the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field, make_dataclass
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

__all__ = ["BayesianOptions", "EvaluateOptions", "ExportOptions", "OnnxOptions", "PredictOptions", "TrainConfig"]


@dataclass
class StageBudget:
    max_steps: int = MISSING
    lr_scale: float = MISSING
    val_every: int = MISSING


@dataclass
class FeatureStageBudget(StageBudget):
    feature_crops: int = MISSING
    feature_batch_size: int = MISSING


@dataclass
class FinetuneAllBudget(StageBudget):
    freeze_bn: bool = MISSING
    keep_better_start: bool = MISSING


@dataclass
class StageBudgets:
    separate: StageBudget = field(default_factory=StageBudget)
    finetune_fc: FeatureStageBudget = field(default_factory=FeatureStageBudget)
    finetune_all: FinetuneAllBudget = field(default_factory=FinetuneAllBudget)
    single: StageBudget = field(default_factory=StageBudget)


@dataclass
class SweepSettings:
    name: str = MISSING
    max_failure_rate: float = MISSING
    summarize: bool = MISSING


@dataclass
class _TrainKeys:
    name: str = MISSING
    seed: int = MISSING
    standardize_targets: bool = MISSING
    standardize_orientation: bool = MISSING
    crop_pose: bool = MISSING
    compile: bool = MISSING
    resume: str = MISSING
    fail_on_nonfinite: bool = MISSING
    baseline: Optional[str] = MISSING
    evaluate_at_end: bool = MISSING
    stages: StageBudgets = field(default_factory=StageBudgets)
    sweep: SweepSettings = field(default_factory=SweepSettings)
    stage: Any = None  # +stage=<name>


#: ``conf/train.yaml``'s own keys (the YAML says what each does); these of no one type (the groups instantiated by
#: ``_target_``, the free-form mappings, ``crop``, ``channels_last``) are checked where they are read
#: (:mod:`reloc.experiment.config_check`)
TrainConfig = make_dataclass("TrainConfig", [(k, Any, field(default=MISSING)) for k in (
    "crop", "augment", "depth_augment", "occlude", "channels_last", "objective", "data", "encoding", "model", "loss",
    "optimizer", "scheduler", "trainer", "logger", "callbacks", "refine", "paths")], bases=(_TrainKeys,))


@dataclass
class BayesianOptions:
    #: 0/1: deterministic (centre crop, dropout off); N > 1: N random crops, dropout on (paper: 30)
    samples: int = 0
    #: keep dropout active while sampling (false: random crops only)
    dropout: bool = True
    #: at most this many rows (frames x samples) per network pass; a frame's samples stay together
    max_rows: Optional[int] = 512


@dataclass
class EvaluateOptions(TrainConfig):
    #: a checkpoint to evaluate; null: ``${paths.exp_dir}/<stage>/final.ckpt`` of the run the overrides describe
    ckpt_path: Optional[str] = None
    #: test | val | train
    split: str = "test"
    #: null: ``<checkpoint folder>/eval-<split>[-bayes<N>][-<checkpoint name unless final>]``
    out_dir: Optional[str] = None
    #: also write table.md and the figures (reloc.report)
    report: bool = True
    bayesian: BayesianOptions = field(default_factory=BayesianOptions)


@dataclass
class PredictOptions(TrainConfig):
    #: a checkpoint to predict with; null: the final checkpoint of the run the overrides describe
    ckpt_path: Optional[str] = None
    #: a 7-Scenes sequence (or scene) folder or a TUM RGB-D sequence folder; null: ``split`` of data=...
    input: Optional[str] = None
    #: auto (from the folder's files) | 7scenes | tum
    input_format: str = "auto"
    #: with input=null: test | val | train of the configured dataset
    split: str = "test"
    #: null: camera-intrinsics.txt / the 7-Scenes or TUM default; a TUM preset (freiburg1|2|3) or a 3x3 matrix
    intrinsics: Any = None
    #: stored depth units per metre; null: 1000 (7-Scenes millimetres), 5000 (TUM)
    depth_scale: Optional[float] = None
    #: TUM: seconds within which a colour frame is paired with a depth image
    max_dt: float = 0.02
    #: resize frames to this short side before the crop; null: the checkpoint's (data.short_side of its run)
    short_side: Optional[int] = None
    #: null: the primary head (fused | pose | stage one: color); or color | depth of a dual-stream checkpoint
    head: Optional[str] = None
    #: null: ``<checkpoint folder>/predict-<input folder or split>[-bayes<N>][-<checkpoint name unless final>]``
    out_dir: Optional[str] = None
    #: frames per network pass; null: data.eval_batch_size
    batch_size: Optional[int] = None
    #: DataLoader workers decoding and resizing frames while the network runs (0: in turn); null: data.num_workers
    num_workers: Optional[int] = 1
    #: frames with a valid depth in fewer of their pixels: the dual-stream network's colour stream gives the pose
    #: (flagged depth_fallback); a depth PoseNet refuses them
    min_valid_depth: float = 0.1
    #: auto (ONNX Runtime on a CPU, else eager PyTorch; sampling: eager) | eager | torchscript | onnx
    backend: str = "auto"
    bayesian: BayesianOptions = field(default_factory=BayesianOptions)


@dataclass
class OnnxOptions:
    #: ONNX opset (>= 17)
    opset: int = 18
    #: auto: torch.export-based (dynamo), the TorchScript-based one if that fails | dynamo | legacy
    exporter: str = "auto"


@dataclass
class ExportOptions(TrainConfig):
    #: a checkpoint to export; null: the final checkpoint of the run the overrides describe
    ckpt_path: Optional[str] = None
    #: null: ``<checkpoint folder>/export[-<checkpoint name unless final>]``
    out_dir: Optional[str] = None
    #: null: the primary head (fused | pose | stage one: color); or color | depth of a dual-stream checkpoint
    head: Optional[str] = None
    #: model.ts (torch.jit.trace) and/or model.onnx
    formats: List[str] = field(default_factory=lambda: ["torchscript", "onnx"])
    #: batch of the example inputs the models are traced with (the exported models take any batch)
    batch_size: int = 2
    #: recorded in export.json (and used for frame_size); null: the checkpoint's
    short_side: Optional[int] = None
    #: [H, W] of the camera's frames: also export pipeline.ts/.onnx (encoding + crop + network, batch 1)
    frame_size: Optional[List[int]] = None
    #: compare the exported models with PyTorch on random inputs of batch batch_size + 1
    check: bool = True
    #: largest accepted difference of a pose value in that check
    atol: float = 1.0e-4
    onnx: OnnxOptions = field(default_factory=OnnxOptions)


@dataclass
class ReproduceOptions(TrainConfig):
    table: Any = None
    sevenscenes_root: Optional[str] = None
    retrain: bool = False
    runs: Any = None


@dataclass
class MapOptions(TrainConfig):
    out: Optional[str] = None


_store = ConfigStore.instance()
for _name, _node in (("train_schema", TrainConfig), ("evaluate_options", EvaluateOptions),
                     ("predict_options", PredictOptions), ("export_options", ExportOptions),
                     ("reproduce_options", ReproduceOptions), ("map_options", MapOptions)):
    _store.store(name=_name, node=_node)
