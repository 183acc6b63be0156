"""Error measures of the thesis's experiments (chapter 6).

The error of flowline p at sample i against a reference is
e_p(i) = |X_p^i − X̃_p^i| / r_M; a per-flowline statistic ε(e_p) (the maximum, or the
last sample) is summarised by E(e_th), the percentage of flowlines with ε below e_th.
"""
import torch


def sample_errors(points, reference, characteristic_length):
    """(n, P, 3), (n, P, 3), float → (n, P): distances between samples in units of r_M."""
    if points.shape != reference.shape or points.shape[-1] != 3:
        raise ValueError(f"points and reference must have one shape (n, P, 3), got {tuple(points.shape)} and {tuple(reference.shape)}")
    return torch.linalg.vector_norm(points - reference, dim=-1) / characteristic_length


def error_curve(statistic, thresholds):
    """E(e_th): percentage of entries of ``statistic`` (P,) below each threshold (m,) → (m,)."""
    statistic = torch.as_tensor(statistic)
    thresholds = torch.as_tensor(thresholds, dtype=statistic.dtype, device=statistic.device)
    return 100.0 * (statistic.unsqueeze(0) < thresholds.unsqueeze(1)).to(statistic.dtype).mean(1)
