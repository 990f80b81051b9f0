"""Losses: L_phase, L_rate, L_task and the LwF distillation term, against hand computations."""

from __future__ import annotations

import pytest
import torch

from gaittools.conventions import RATE_LOSS_WEIGHT
from gaittools.losses import distill_loss, phase_loss, rate_loss, task_loss


def _pair(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g)


def test_phase_loss_is_mse_of_sin_and_cos_only():
    pred, target = _pair()
    expected = ((pred[:, 0] - target[:, 0]) ** 2 + (pred[:, 1] - target[:, 1]) ** 2).sum() / (2 * pred.shape[0])
    torch.testing.assert_close(phase_loss(pred, target), expected)
    changed = pred.clone()
    changed[:, 2] += 100.0  # the rate does not enter L_phase
    torch.testing.assert_close(phase_loss(changed, target), expected)


def test_rate_and_task_loss():
    pred, target = _pair()
    rate = torch.mean((pred[:, 2] - target[:, 2]) ** 2)
    torch.testing.assert_close(rate_loss(pred, target), rate)
    assert RATE_LOSS_WEIGHT == 0.02
    torch.testing.assert_close(task_loss(pred, target), phase_loss(pred, target) + 0.02 * rate)
    torch.testing.assert_close(task_loss(pred, target, rate_weight=0.0), phase_loss(pred, target))


def test_losses_are_zero_at_the_truth_and_work_on_sequences():
    _, target = _pair()
    assert task_loss(target, target).item() == 0.0
    seq_p, seq_t = torch.randn(4, 50, 3), torch.randn(4, 50, 3)
    torch.testing.assert_close(phase_loss(seq_p, seq_t), phase_loss(seq_p.reshape(-1, 3), seq_t.reshape(-1, 3)))


def test_mask_selects_samples():
    pred, target = _pair()
    mask = torch.zeros(pred.shape[0], dtype=torch.bool)
    mask[::3] = True
    torch.testing.assert_close(task_loss(pred, target, mask), task_loss(pred[mask], target[mask]))
    with pytest.raises(ValueError, match="mask"):
        task_loss(pred, target, mask.float())
    with pytest.raises(ValueError, match="zero samples"):
        task_loss(pred, target, torch.zeros_like(mask))


def test_distill_loss_matches_the_paper_and_detaches_the_teacher():
    student, teacher = _pair(seed=1)
    student.requires_grad_(True)
    teacher.requires_grad_(True)
    expected = (torch.mean((student[:, :2] - teacher[:, :2]) ** 2)
                + 0.02 * torch.mean((student[:, 2] - teacher[:, 2]) ** 2))
    loss = distill_loss(student, teacher)
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert student.grad is not None and torch.any(student.grad != 0)
    assert teacher.grad is None


def test_shape_errors_name_the_problem():
    pred, target = _pair()
    with pytest.raises(ValueError, match="shape"):
        phase_loss(pred, target[:-1])
    with pytest.raises(ValueError, match="last dimension must be 3"):
        phase_loss(pred[:, :2], target[:, :2])
