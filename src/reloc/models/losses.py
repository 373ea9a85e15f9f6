"""Pose regression losses: the paper's Euclidean loss, L1, learned homoscedastic weighting, dual stream.

Notation: a batch of ``N`` predictions ``(p̂, q̂)`` (position, *raw* predicted quaternion, as
the network outputs it) and ground truth ``(p, q)`` (metres; unit quaternion, ``qw >= 0``; the
target quaternion is passed through :func:`reloc.common.geometry.canonical_quaternion`, a no-op for
targets that already follow the convention). Per head, two distances ``Lp`` and ``Lq``:

- ``"euclidean"`` (the paper's eq. (2), Caffe's ``EuclideanLoss``, ``1/(2N) Σ_n ‖x̂_n − x_n‖²``):
  ``Lp = 1/(2N) Σ_n ‖p̂_n − p_n‖²``, ``Lq = 1/(2N) Σ_n ‖q̂_n − q_n‖²``
  (mean over the batch of half the squared L2 distance).
- ``"l1"``: ``Lp = 1/N Σ_n ‖p̂_n − p_n‖₁``, ``Lq = 1/N Σ_n ‖q̂_n − q_n‖₁`` (absolute values summed over
  the 3 / 4 components, mean over the batch; ``torch.nn.L1Loss`` as MapNet uses it would also
  divide by 3 / 4).
- ``"l2"``: ``Lp = 1/N Σ_n ‖p̂_n − p_n‖₂`` (not squared, PoseNet paper / Kendall & Cipolla), same for ``Lq``.

The heads of a PoseNet output (``aux`` = ``[reg1, reg2]`` when present, and the final ``pose``)
are combined with ``aux_weights = (w_reg1, w_reg2, w_final)`` (PoseNet's 0.3 / 0.3 / 1) into
``P = Σ_h w_h·Lp_h`` and ``Q = Σ_h w_h·Lq_h``; heads absent from the output (the aux heads in
eval mode) are left out. Then:

- fixed weighting (``euclidean``, ``l1``): ``E = pos_weight·P + beta·Q`` — eq. (3)
  ``E = E_p + λ·E_q`` with ``λ = beta``, and the per-stream positional weight of Sec. IV-A
  (colour ``pos_weight=1, beta=250``; depth ``pos_weight=1.2, beta=300``, Second Floor values).
- learned weighting (Kendall & Cipolla, CVPR 2017): ``E = exp(−s_x)·P + s_x + exp(−s_q)·Q + s_q``
  with learnable ``s_x`` (init 0) and ``s_q`` (init −3); the trainer must give
  ``loss.parameters()`` to its optimiser.

Translation targets are *not* normalised: positions stay in metres (as MapNet keeps 7-Scenes),
so ``beta`` balances metres against quaternion units.

Every loss returns ``(total, parts)``: ``total`` a scalar tensor with gradient; ``parts`` a dict
of detached scalars for logging: ``total``, ``pos`` / ``ori`` (the final head's ``Lp`` / ``Lq``),
``final`` (the final head's weighted loss), and for each aux head present ``reg1_pos``,
``reg1_ori``, ``reg1`` (likewise ``reg2``); learned weighting adds ``s_x`` and ``s_q``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from reloc.common.geometry import canonical_quaternion

__all__ = [
    "DISTANCES",
    "pose_distances",
    "PoseLoss",
    "EuclideanLoss",
    "L1Loss",
    "LearnedWeightingLoss",
    "DualStreamLoss",
    "STAGE_TERMS",
    "COLOR_DEFAULTS",
    "DEPTH_DEFAULTS",
    "FUSED_DEFAULTS",
    "build_dual_loss",
    "build_loss",
]

log = logging.getLogger("reloc.models.losses")

DISTANCES = ("euclidean", "l1", "l2")
HEADS = ("reg1", "reg2", "final")
DEFAULT_AUX_WEIGHTS = (0.3, 0.3, 1.0)


def pose_distances(pred: Tensor, gt: Tensor, distance: str = "euclidean", normalize_pred_quat: bool = False) -> tuple[Tensor, Tensor]:
    """``(Lp, Lq)`` of ``(N, 7)`` predictions against ``(N, 7)`` ground truth (see the module docstring)."""
    if pred.ndim != 2 or pred.shape[-1] != 7 or pred.shape != gt.shape:
        raise ValueError(f"expected pred and gt of shape (N, 7), got {tuple(pred.shape)} and {tuple(gt.shape)}")
    q_hat = pred[:, 3:]
    if normalize_pred_quat:
        q_hat = q_hat / q_hat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    dp = pred[:, :3] - gt[:, :3].to(pred.dtype)
    dq = q_hat - canonical_quaternion(gt[:, 3:].to(pred.dtype))
    if distance == "euclidean":
        return 0.5 * dp.pow(2).sum(-1).mean(), 0.5 * dq.pow(2).sum(-1).mean()
    if distance == "l1":
        return dp.abs().sum(-1).mean(), dq.abs().sum(-1).mean()
    if distance == "l2":
        return dp.norm(dim=-1).mean(), dq.norm(dim=-1).mean()
    raise ValueError(f"distance must be one of {DISTANCES}, got {distance!r}")


def _heads(out: Mapping[str, Any] | Tensor) -> list[tuple[str, Tensor]]:
    if isinstance(out, Tensor):
        return [("final", out)]
    if "pose" not in out:
        raise KeyError(f"model output has no 'pose' (keys: {sorted(out)})")
    aux = list(out.get("aux") or [])
    if len(aux) not in (0, 2):
        raise ValueError(f"expected 0 or 2 auxiliary poses, got {len(aux)}")
    return list(zip(("reg1", "reg2"), aux)) + [("final", out["pose"])]


class PoseLoss(nn.Module):
    """A pose loss over PoseNet output heads (see the module docstring).

    Args:
        distance: ``"euclidean"`` (½‖·‖², the paper), ``"l1"`` or ``"l2"``.
        weighting: ``"fixed"`` (``pos_weight·P + beta·Q``) or ``"learned"`` (Kendall & Cipolla).
        beta: λ, the orientation weight (fixed weighting).
        pos_weight: the position weight (fixed weighting).
        aux_weights: weights of the reg1, reg2 and final heads.
        s_x_init, s_q_init: initial learned log-variances (learned weighting).
        normalize_pred_quat: compare the *normalised* predicted quaternion (default False: raw,
            as in PoseNet and the paper).

    ``forward(out, gt)``: ``out`` a PoseNet output dict (or a ``(B, 7)`` tensor), ``gt`` ``(B, 7)``;
    returns ``(total, parts)``.
    """

    def __init__(
        self,
        distance: str = "euclidean",
        weighting: str = "fixed",
        beta: float = 250.0,
        pos_weight: float = 1.0,
        aux_weights: Sequence[float] = DEFAULT_AUX_WEIGHTS,
        s_x_init: float = 0.0,
        s_q_init: float = -3.0,
        normalize_pred_quat: bool = False,
    ) -> None:
        super().__init__()
        if distance not in DISTANCES:
            raise ValueError(f"distance must be one of {DISTANCES}, got {distance!r}")
        if weighting not in ("fixed", "learned"):
            raise ValueError(f"weighting must be 'fixed' or 'learned', got {weighting!r}")
        aux_weights = tuple(float(w) for w in aux_weights)
        if len(aux_weights) != 3:
            raise ValueError(f"aux_weights must hold 3 weights (reg1, reg2, final), got {aux_weights}")
        self.distance = distance
        self.weighting = weighting
        self.beta = float(beta)
        self.pos_weight = float(pos_weight)
        self.aux_weights = dict(zip(HEADS, aux_weights))
        self.normalize_pred_quat = bool(normalize_pred_quat)
        if weighting == "learned":
            self.s_x = nn.Parameter(torch.tensor(float(s_x_init)))
            self.s_q = nn.Parameter(torch.tensor(float(s_q_init)))
        else:
            self.s_x = None
            self.s_q = None

    def _weights(self) -> tuple[Tensor | float, Tensor | float]:
        if self.weighting == "learned":
            return torch.exp(-self.s_x), torch.exp(-self.s_q)
        return self.pos_weight, self.beta

    def forward(self, out: Mapping[str, Any] | Tensor, gt: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        wp, wq = self._weights()
        parts: dict[str, Tensor] = {}
        P: Tensor | float = 0.0
        Q: Tensor | float = 0.0
        for head, pred in _heads(out):
            lp, lq = pose_distances(pred, gt, self.distance, self.normalize_pred_quat)
            w = self.aux_weights[head]
            P = P + w * lp
            Q = Q + w * lq
            if head == "final":
                parts["pos"], parts["ori"] = lp.detach(), lq.detach()
            else:
                parts[f"{head}_pos"], parts[f"{head}_ori"] = lp.detach(), lq.detach()
            parts[head] = (wp * lp + wq * lq).detach()
        total = wp * P + wq * Q
        if self.weighting == "learned":
            total = total + self.s_x + self.s_q
            parts["s_x"], parts["s_q"] = self.s_x.detach().clone(), self.s_q.detach().clone()
        parts["total"] = total.detach()
        return total, parts

    def extra_repr(self) -> str:
        w = f"beta={self.beta}, pos_weight={self.pos_weight}" if self.weighting == "fixed" else "learned s_x, s_q"
        return f"distance={self.distance}, {w}, aux_weights={tuple(self.aux_weights.values())}"


class EuclideanLoss(PoseLoss):
    """The paper's loss: ``pos_weight·Ep + beta·Eq`` with Caffe's ``1/(2N) Σ‖·‖²`` per part."""

    def __init__(self, beta: float = 250.0, pos_weight: float = 1.0, aux_weights: Sequence[float] = DEFAULT_AUX_WEIGHTS, normalize_pred_quat: bool = False) -> None:
        super().__init__("euclidean", "fixed", beta, pos_weight, aux_weights, normalize_pred_quat=normalize_pred_quat)


class L1Loss(PoseLoss):
    """``pos_weight·Lp + beta·Lq`` with ``L = mean over the batch of ‖·‖₁``."""

    def __init__(self, beta: float = 250.0, pos_weight: float = 1.0, aux_weights: Sequence[float] = DEFAULT_AUX_WEIGHTS, normalize_pred_quat: bool = False) -> None:
        super().__init__("l1", "fixed", beta, pos_weight, aux_weights, normalize_pred_quat=normalize_pred_quat)


class LearnedWeightingLoss(PoseLoss):
    """Kendall & Cipolla's ``exp(−s_x)·Lx + s_x + exp(−s_q)·Lq + s_q`` (``distance`` l1 by default)."""

    def __init__(self, distance: str = "l1", s_x_init: float = 0.0, s_q_init: float = -3.0, aux_weights: Sequence[float] = DEFAULT_AUX_WEIGHTS, normalize_pred_quat: bool = False) -> None:
        super().__init__(distance, "learned", aux_weights=aux_weights, s_x_init=s_x_init, s_q_init=s_q_init, normalize_pred_quat=normalize_pred_quat)


# --------------------------------------------------------------------------------------------
# dual stream

#: the active terms per training stage (Sec. IV): stage 1 trains the two streams on their own
#: poses; stages 2 (fusion FC only) and 3 (whole network) train on the fused pose.
STAGE_TERMS: dict[int, tuple[str, ...]] = {1: ("color", "depth"), 2: ("fused",), 3: ("fused",)}
TERMS = ("color", "depth", "fused")

#: the per-term Euclidean loss weights of :class:`DualStreamLoss`'s defaults (Second Floor values of Sec. V-A;
#: the fused pose uses the colour weights)
COLOR_DEFAULTS: dict[str, Any] = {"beta": 250.0, "pos_weight": 1.0}
DEPTH_DEFAULTS: dict[str, Any] = {"beta": 300.0, "pos_weight": 1.2}
FUSED_DEFAULTS: dict[str, Any] = {"beta": 250.0, "pos_weight": 1.0}


def _resolve_terms(terms: Iterable[str] | int | str | None, stage: int | str | None) -> tuple[str, ...]:
    if terms is not None and stage is not None:
        raise ValueError("give either terms or stage, not both")
    if terms is None and stage is None:
        stage = 1
    if isinstance(terms, (int, str)) and not (isinstance(terms, str) and terms in TERMS):
        stage, terms = terms, None
    if stage is not None:
        s = int(str(stage).lower().removeprefix("stage"))
        if s not in STAGE_TERMS:
            raise ValueError(f"stage must be one of {sorted(STAGE_TERMS)}, got {stage!r}")
        return STAGE_TERMS[s]
    terms = (terms,) if isinstance(terms, str) else tuple(terms)
    bad = [t for t in terms if t not in TERMS]
    if bad or not terms:
        raise ValueError(f"terms must be a non-empty subset of {TERMS}, got {terms}")
    return tuple(t for t in TERMS if t in terms)


class DualStreamLoss(nn.Module):
    """Loss of a :class:`~reloc.models.DualStream` output: colour, depth and fused terms.

    ``total = Σ_{t in active terms} term_weight_t · loss_t(output_t, gt)`` where the colour and
    depth terms are the streams' own losses (all their heads, aux included when present) and the
    fused term is the loss of ``out["pose"]``.

    Args:
        color, depth, fused: the per-term :class:`PoseLoss` (defaults: Euclidean with colour
            ``pos_weight=1, beta=250``, depth ``1.2, 300``, fused ``1, 250``).
        terms: the active terms (a subset of ``color``, ``depth``, ``fused``), or
        stage: ``1`` → colour + depth (default), ``2`` / ``3`` → fused only.
        term_weights: optional multiplier per term (default 1).
        log_inactive: also evaluate inactive terms (no gradient) for logging, when their
            outputs are present.

    ``parts`` keys are prefixed by the term: ``color/pos``, ``depth/reg1``, ``fused/total`` ...,
    plus ``total``. Use :meth:`set_terms` to switch stage on the same object.
    """

    def __init__(
        self,
        color: PoseLoss | None = None,
        depth: PoseLoss | None = None,
        fused: PoseLoss | None = None,
        terms: Iterable[str] | None = None,
        stage: int | str | None = None,
        term_weights: Mapping[str, float] | None = None,
        log_inactive: bool = True,
    ) -> None:
        super().__init__()
        self.color = color if color is not None else EuclideanLoss(**COLOR_DEFAULTS)
        self.depth = depth if depth is not None else EuclideanLoss(**DEPTH_DEFAULTS)
        self.fused = fused if fused is not None else EuclideanLoss(**FUSED_DEFAULTS)
        self.terms = _resolve_terms(terms, stage)
        tw = dict(term_weights or {})
        bad = [k for k in tw if k not in TERMS]
        if bad:
            raise ValueError(f"term_weights keys must be in {TERMS}, got {bad}")
        self.term_weights = {t: float(tw.get(t, 1.0)) for t in TERMS}
        self.log_inactive = bool(log_inactive)

    def set_terms(self, terms: Iterable[str] | None = None, stage: int | str | None = None) -> DualStreamLoss:
        self.terms = _resolve_terms(terms, stage)
        return self

    @staticmethod
    def _output(out: Mapping[str, Any], term: str) -> Any:
        if term == "fused":
            return {"pose": out["pose"]} if "pose" in out else None
        return out.get(term)

    def forward(self, out: Mapping[str, Any], gt: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        total: Tensor | None = None
        parts: dict[str, Tensor] = {}
        for term in TERMS:
            active = term in self.terms
            sub = self._output(out, term)
            if sub is None:
                if active:
                    raise KeyError(f"dual-stream loss term {term!r} is active but the output has no {term!r} entry")
                continue
            loss_fn = getattr(self, term)
            if active:
                value, p = loss_fn(sub, gt)
                value = self.term_weights[term] * value
                total = value if total is None else total + value
            elif self.log_inactive:
                with torch.no_grad():
                    _, p = loss_fn(sub, gt)
            else:
                continue
            parts.update({f"{term}/{k}": v for k, v in p.items()})
        assert total is not None
        parts["total"] = total.detach()
        return total, parts

    def extra_repr(self) -> str:
        return f"terms={self.terms}, term_weights={self.term_weights}"


# --------------------------------------------------------------------------------------------
# from a config


#: the loss of a loss config that names its ``kind`` instead of a ``_target_``
KIND_TARGETS = {"euclidean": f"{__name__}.EuclideanLoss", "l1": f"{__name__}.L1Loss",
                "learned": f"{__name__}.LearnedWeightingLoss"}


def build_loss(cfg: Any, stream: str | None = None) -> PoseLoss:
    """The loss of a loss config (``conf/loss/*.yaml``) for ``stream`` (``color``, ``depth``, ``fused`` or None).

    Hydra instantiates the config's ``_target_`` (:class:`EuclideanLoss`, :class:`L1Loss`,
    :class:`LearnedWeightingLoss`) with its shared keys (``aux_weights``, ...) and the keys of the stream's own
    entry (``color: {pos_weight: 1.0, beta: 25.0}``: λ of eq. (3) is ``beta``). A key the loss does not take
    is a ``ValueError`` naming it.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    from reloc.common.config import to_plain

    cfg = dict(to_plain(cfg))
    own = (cfg.get(stream) if stream else None) or {}
    shared = {k: v for k, v in cfg.items() if k not in (*TERMS, "kind")}
    if "_target_" not in cfg and cfg.get("kind") in KIND_TARGETS:  # a config naming its kind only
        shared["_target_"] = KIND_TARGETS[cfg["kind"]]
    if "_target_" not in shared:
        raise ValueError(f"loss config {sorted(cfg)}: no _target_ (e.g. reloc.models.losses.EuclideanLoss)")
    try:
        return instantiate({**shared, **own}, _convert_="all")
    except InstantiationException as e:
        raise ValueError(f"loss config{f' ({stream} stream)' if stream else ''}: {e.__cause__ or e}") from e


def build_dual_loss(cfg: Any, terms: Iterable[str]) -> DualStreamLoss:
    """The :class:`DualStreamLoss` of a loss config: each term's loss by :func:`build_loss`, ``terms`` active."""
    return DualStreamLoss(*(build_loss(cfg, t) for t in TERMS), terms=list(terms))
