"""The one inference loop (:func:`run_batches`) and its sampling: a centre crop, or MC dropout over random crops.

:func:`run_batches` runs every network pass over frames in reloc (evaluation's :func:`reloc.scoring.scorer.run_model`,
the :class:`~reloc.inference.relocalizer.Relocalizer` and ``reloc.predict``, stage two's feature pass): batches moved to
a device, one step per batch under ``torch.inference_mode``; what a step runs (the stage module through
:func:`predict_batch`, a TorchScript or ONNX backend, the streams alone) is the caller's.

Kendall & Cipolla's Bayesian PoseNet, and the paper's Bayesian dual-stream CNN (section V-C): the
dropout layers stay active at test time, every frame is cropped ``samples`` times at random (30 in
the paper), the network's outputs are averaged, and their spread is the per-frame uncertainty::

    from reloc.experiment.stages.sampling import predict
    heads = predict(module, batch, samples=30)   # module: a stage LightningModule, batch: raw, on its device
    pose, position_std_m, orientation_std_deg = heads["fused"]

- Only the dropout modules switch to train mode (:func:`reloc.models.dropout_active`); batch norm
  stays in eval mode, so its running statistics neither change nor depend on the batch.
- The ``samples`` crops of a frame go through the network together, as one batch
  (:class:`reloc.data.transforms.BatchPreprocessor` with ``n_crops=samples`` returns them frame-major:
  frame 0's crops, then frame 1's, ...). ``max_rows`` splits a batch of frames into passes of at
  most that many rows, never splitting a frame's samples.
- Positions are averaged; quaternions are averaged after aligning their signs (q and -q are the same
  rotation) and renormalised onto ``qw >= 0`` (:func:`reloc.common.geometry.mean_pose`).
- The uncertainty of a frame is the RMS distance of the sampled positions from their mean
  (``position_std_m``) and the RMS angle of the sampled rotations from the mean rotation
  (``orientation_std_deg``).

``samples=1`` is one centre crop (the deterministic evaluation crop); with ``dropout=False`` it is
exactly the deterministic prediction. ``samples > 1`` always takes random crops.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import torch

from reloc.common.config import check_samples
from reloc.common.geometry import mean_pose, normalize_pose, rotate_camera
from reloc.experiment.registry import FUSION_TRAINED_STAGES
from reloc.models import dropout_active

__all__ = ["run_batches", "predict", "predict_batch", "forward_samples", "aggregate", "frame_chunks",
           "slice_batch"]

#: one head's Bayesian prediction: (mean pose (B, 7), position_std_m (B,), orientation_std_deg (B,))
HeadPrediction = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def run_batches(step: Callable[[dict], Any], batches: Iterable[dict], device: torch.device | str | None = None,
                context: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext) -> list:
    """``[step(batch) for batch in batches]``, each batch's tensors on ``device`` first (``None``: where they are),
    under ``torch.inference_mode`` and ``context()`` (e.g. a precision's autocast): the loop every caller shares."""
    with torch.inference_mode(), context():
        return [step(b if device is None else {k: v.to(device) if torch.is_tensor(v) else v for k, v in b.items()})
                for b in batches]


@contextlib.contextmanager
def _eval_mode(module: torch.nn.Module) -> Iterator[None]:
    """The module in eval mode inside (batch norm frozen), its previous mode restored after."""
    was = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was)


def forward_samples(module, batch: dict, samples: int, dropout: bool = True) -> tuple[dict, dict]:
    """One pass of ``samples`` crops per frame of a raw batch through ``module``'s network.

    ``module`` is a stage LightningModule (anything with ``preprocess``, ``net_inputs``, ``model`` and
    ``head_poses``), put in eval mode for the pass with only its dropout modules active when
    ``dropout``. Returns ``(inputs, outputs)``: the preprocessed batch (``B·samples`` rows, frame-major,
    with ``frame_index``) and the network's output dict. No gradients are recorded. One centre crop with dropout
    off is the module's ``eval_outputs`` where it has one (:meth:`reloc.experiment.stages.base.PoseStage.eval_outputs`,
    which validation runs too); random crops always run the whole network.
    """
    samples = check_samples(samples, least=1)
    with torch.no_grad(), _eval_mode(module), dropout_active(module.model, bool(dropout)):
        b = module.preprocess(batch, train=False, n_crops=samples)
        centre = getattr(module, "eval_outputs", None) if samples == 1 and not dropout else None
        out = centre(b) if centre is not None else module.model(*module.net_inputs(b))
    return b, out


def aggregate(module, inputs: dict, outputs: dict, samples: int) -> dict[str, HeadPrediction]:
    """``{head: (mean pose, position_std_m, orientation_std_deg)}`` from :func:`forward_samples`'s result.

    The poses are computed in float64 (the means and spreads of nearly identical samples stay exact).
    """
    samples = check_samples(samples, least=1)
    fi = inputs["frame_index"]
    rows = fi.shape[0]
    if rows % samples:
        raise ValueError(f"{rows} rows are not a whole number of frames of {samples} samples")
    n_frames = rows // samples
    expected = torch.arange(n_frames, device=fi.device).repeat_interleave(samples)
    if not torch.equal(fi, expected):
        raise ValueError("the preprocessed rows are not frame-major (frame 0's samples, then frame 1's, ...)")
    turn = inputs.get("crop_rotation")  # crop_pose: each crop's prediction turned back to the centre crop's camera
    heads = {}
    for head, pose in module.head_poses(outputs).items():
        pose = normalize_pose(pose.detach().double())
        if turn is not None:
            pose = rotate_camera(pose, turn.transpose(1, 2))
        pose = pose.reshape(n_frames, samples, 7)
        heads[head] = mean_pose(pose, dim=-2)
    return heads


def frame_chunks(n_frames: int, samples: int, max_rows: int | None) -> list[slice]:
    """Slices of frames so that each pass has at most ``max_rows`` rows (at least one whole frame)."""
    per_pass = n_frames if not max_rows else max(1, int(max_rows) // samples)
    return [slice(i, min(i + per_pass, n_frames)) for i in range(0, n_frames, per_pass)]


def slice_batch(batch: dict, sl: slice, n: int) -> dict:
    """Frames ``sl`` of a batch of ``n`` frames (per-frame tensors and lists sliced, the rest kept)."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == n:
            out[k] = v[sl]
        elif isinstance(v, (list, tuple)) and len(v) == n:
            out[k] = list(v[sl])
        else:
            out[k] = v
    return out


def predict(
    module, batch: dict, samples: int, dropout: bool = True, max_rows: int | None = None
) -> dict[str, HeadPrediction]:
    """Bayesian prediction of every head of ``module`` for a raw batch (see the module docstring).

    Args:
        module: a stage LightningModule (``reloc.experiment.stages``), on the batch's device.
        batch: a raw collated batch (uint8 colour, metric depth, ``K``, ...) on that device.
        samples: crops (network samples) per frame; 30 in the paper.
        dropout: keep the dropout layers active (Monte Carlo dropout); ``False`` leaves only the
            crops random.
        max_rows: at most this many rows (frames × samples) per network pass; ``None``: the whole batch.

    Returns ``{head: (pose (B, 7) float64 with qw >= 0, position_std_m (B,), orientation_std_deg (B,))}``.
    """
    samples = check_samples(samples, least=1)
    parts = [aggregate(module, inputs, outputs, samples)
             for inputs, outputs in _passes(module, batch, samples, dropout, max_rows)]
    return {h: tuple(torch.cat([p[h][i] for p in parts]) for i in range(3)) for h in parts[0]}  # type: ignore[misc]


def _passes(module, batch: dict, samples: int, dropout: bool, max_rows: int | None) -> Iterator[tuple[dict, dict]]:
    """:func:`forward_samples` over the frames of a raw batch, at most ``max_rows`` rows a pass."""
    n = int(batch["color"].shape[0])
    for sl in frame_chunks(n, samples, max_rows):
        sub = batch if (sl.start == 0 and sl.stop == n) else slice_batch(batch, sl, n)
        yield forward_samples(module, sub, samples, dropout)


def _dual_halves(model) -> int | None:
    """Width of the colour half of a dual-stream model's ``concat`` (None for a PoseNet)."""
    if not hasattr(model, "color_stream") or not hasattr(model, "concat_dim"):
        return None
    stream = model.color_stream
    return int(stream.feat_dim if getattr(model, "fusion_point", "final") == "final" else stream.aux_fc_dim)


def row_activations(module, out: dict) -> dict[str, torch.Tensor]:
    """Per-row mean activations of the colour/depth halves of ``concat`` and of ``fused_feat`` (dual-stream)."""
    dc = _dual_halves(module.model)
    if dc is None or "concat" not in out:
        return {}
    concat = out["concat"].detach().double()
    acts = {"colour (concat)": concat[:, :dc].mean(dim=1), "depth (concat)": concat[:, dc:].mean(dim=1)}
    if getattr(module, "stage_name", None) in FUSION_TRAINED_STAGES and "fused_feat" in out:
        acts["fused"] = out["fused_feat"].detach().double().mean(dim=1)
    return acts


def predict_batch(module, batch: dict, samples: int = 0, dropout: bool = True,
                  max_rows: int | None = None) -> dict[str, dict]:
    """Every head of ``module`` for a raw batch, what :meth:`PoseStage.predict_step` returns.

    ``samples`` 0 or 1: one centre crop, dropout off (the deterministic evaluation); ``> 1``: :func:`predict`'s
    sampling (that many random crops per frame, dropout active when ``dropout``, at most ``max_rows`` rows per
    pass). Returns ``{"heads": {head: (pose (B, 7) float64[, position_std_m, orientation_std_deg])},
    "activations": {name: (B,)}}`` on the CPU.
    """
    bayes = check_samples(samples) > 1
    n_samples = samples if bayes else 1
    heads: dict[str, list[list[torch.Tensor]]] = {}
    acts: dict[str, list[torch.Tensor]] = {}
    for inputs, out in _passes(module, batch, n_samples, dropout and bayes, max_rows if bayes else None):
        if bayes:
            per_head = aggregate(module, inputs, out, n_samples)
        else:
            per_head = {h: (normalize_pose(p.detach().double()),) for h, p in module.head_poses(out).items()}
        for h, vals in per_head.items():
            heads.setdefault(h, []).append([v.cpu() for v in vals])
        for k, v in row_activations(module, out).items():
            acts.setdefault(k, []).append(v.reshape(-1, n_samples).mean(dim=1).cpu())
    return {"heads": {h: tuple(torch.cat(col) for col in zip(*parts)) for h, parts in heads.items()},
            "activations": {k: torch.cat(v) for k, v in acts.items()}}
