"""The losses of the paper, in one place.

Predictions and targets are tensors whose last dimension is the target vector in the order of
:data:`gaittools.conventions.TARGETS`: ``[sin 2πτ, cos 2πτ, τ̇]`` (τ̇ in 1/s).

- ``L_phase``: MSE of the sine and cosine components (mean over both components and all samples);
- ``L_rate``: MSE of τ̇ ((1/s)²);
- ``L_task = L_phase + 0.02 L_rate`` (:data:`~gaittools.conventions.RATE_LOSS_WEIGHT`), the
  training objective of pre-training, Stage 1 and Stage 2 updates;
- ``L_distill = MSE(φ̂ˢ, φ̂ᵀ) + 0.02 MSE(τ̇ˢ, τ̇ᵀ)``, the LwF term between student and frozen
  teacher outputs (Stage 1: ``L_S1 = L_task + λ L_distill``).

Validation, ``L_ref`` and ``L_t`` use ``L_phase`` only. An optional boolean ``mask`` (the leading
dimensions of the inputs) restricts every loss to the selected samples.
"""

from __future__ import annotations

import torch

from gaittools.conventions import N_TARGETS, PHASE_TARGETS, RATE_LOSS_WEIGHT, TARGETS

_PHASE = slice(TARGETS.index(PHASE_TARGETS[0]), TARGETS.index(PHASE_TARGETS[1]) + 1)
_RATE = TARGETS.index("tau_dot")


def _check(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, *, names: tuple[str, str]
           ) -> tuple[torch.Tensor, torch.Tensor]:
    if pred.shape != target.shape:
        raise ValueError(f"{names[0]} shape {tuple(pred.shape)} != {names[1]} shape {tuple(target.shape)}")
    if pred.shape[-1] != N_TARGETS:
        raise ValueError(f"{names[0]}: last dimension must be {N_TARGETS} ({', '.join(TARGETS)}), "
                         f"got {pred.shape[-1]}")
    if mask is not None:
        if mask.dtype != torch.bool or mask.shape != pred.shape[:-1]:
            raise ValueError(f"mask: expected a bool tensor of shape {tuple(pred.shape[:-1])}, "
                             f"got {mask.dtype} {tuple(mask.shape)}")
        pred, target = pred[mask], target[mask]
    if pred.numel() == 0:
        raise ValueError("loss over zero samples")
    return pred, target


def phase_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """L_phase: MSE of (sin, cos), averaged over both components and all (masked) samples."""
    pred, target = _check(pred, target, mask, names=("pred", "target"))
    return torch.mean((pred[..., _PHASE] - target[..., _PHASE]) ** 2)


def rate_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """L_rate: MSE of τ̇ in (1/s)²."""
    pred, target = _check(pred, target, mask, names=("pred", "target"))
    return torch.mean((pred[..., _RATE] - target[..., _RATE]) ** 2)


def task_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
              *, rate_weight: float = RATE_LOSS_WEIGHT) -> torch.Tensor:
    """L_task = L_phase + rate_weight · L_rate (the paper: rate_weight = 0.02)."""
    pred, target = _check(pred, target, mask, names=("pred", "target"))
    return phase_loss(pred, target) + rate_weight * rate_loss(pred, target)


def distill_loss(student: torch.Tensor, teacher: torch.Tensor, mask: torch.Tensor | None = None,
                 *, rate_weight: float = RATE_LOSS_WEIGHT) -> torch.Tensor:
    """LwF L_distill = MSE(φ̂ˢ, φ̂ᵀ) + rate_weight · MSE(τ̇ˢ, τ̇ᵀ); the teacher is detached."""
    student, teacher = _check(student, teacher.detach(), mask, names=("student", "teacher"))
    return phase_loss(student, teacher) + rate_weight * rate_loss(student, teacher)


__all__ = ["distill_loss", "phase_loss", "rate_loss", "task_loss"]
