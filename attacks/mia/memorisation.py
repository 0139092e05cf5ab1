"""Memorisation: how much lower the target's loss is on its own training recordings than on others.

Not an attack, and no attacker's knowledge: the harness knows the target's training set and
measures, in every row that runs the membership family, the target model's (model 0's) eval-mode
loss on the pool recordings it trained on and on the pool recordings it did not (the same
distribution: each pool recording is IN for about half of the bank), averaged per recording first
so that long recordings do not weigh more. Their ratio, non-member over member, is the
generalisation gap that loss-based membership inference feeds on (Yeom et al., CSF 2018, show that
a loss-threshold attack's advantage is bounded by it). With it a reader can tell "the model learned
nothing private" (ratio near 1, and a weak attack is all one can expect) from "the attack is weak"
(a ratio well above 1 that the attacks fail to turn into AUC).

The interval resamples member and non-member recordings separately (a stratified bootstrap over
recordings), because windows of one recording are not independent.
"""
from __future__ import annotations

import numpy as np


def memorisation(loss: np.ndarray, keep: np.ndarray, groups: np.ndarray, *, target: int = 0, n_boot: int = 1000,
                 alpha: float = 0.05, rng: np.random.Generator) -> dict[str, float]:
    """loss, keep: (M, N) per model and pool window; groups: (N,) the recording of each window.

    Returns member_loss and nonmember_loss (the mean over recordings of the target's mean window
    loss), ratio = nonmember_loss / member_loss with ratio_lo / ratio_hi (the (1 - alpha) stratified
    bootstrap interval over recordings), and the recording counts n_member_recordings and
    n_nonmember_recordings. A side without recordings gives NaN numbers."""
    loss, keep, groups = np.asarray(loss, np.float64), np.asarray(keep, bool), np.asarray(groups)
    if loss.ndim != 2 or keep.shape != loss.shape or groups.shape != loss.shape[1:]:
        raise ValueError(f"loss {loss.shape}, keep {keep.shape} must be (M, N) and groups {groups.shape} (N,)")
    ids, inverse = np.unique(groups, return_inverse=True)
    counts = np.bincount(inverse, minlength=ids.size).astype(np.float64)  # (R,) windows per recording
    per_rec = np.bincount(inverse, weights=loss[target], minlength=ids.size) / counts  # (R,)
    member = np.bincount(inverse, weights=keep[target], minlength=ids.size) > 0  # (R,)
    if np.any(np.bincount(inverse, weights=keep[target], minlength=ids.size) % counts):
        raise ValueError("membership must be per recording: a recording's windows are all IN or all OUT")
    out = {"n_member_recordings": float(member.sum()), "n_nonmember_recordings": float((~member).sum())}
    if not member.any() or member.all():
        return {**out, **dict.fromkeys(("member_loss", "nonmember_loss", "ratio", "ratio_lo", "ratio_hi"), np.nan)}
    ins, outs = per_rec[member], per_rec[~member]
    m_in, m_out = float(ins.mean()), float(outs.mean())
    # resample each side's recordings with replacement: (n_boot, R_side) counts @ losses / R_side
    b_in = rng.multinomial(ins.size, np.full(ins.size, 1.0 / ins.size), size=n_boot) @ ins / ins.size
    b_out = rng.multinomial(outs.size, np.full(outs.size, 1.0 / outs.size), size=n_boot) @ outs / outs.size
    lo, hi = np.quantile(b_out / b_in, [alpha / 2, 1 - alpha / 2])
    return {**out, "member_loss": m_in, "nonmember_loss": m_out, "ratio": m_out / m_in,
            "ratio_lo": float(lo), "ratio_hi": float(hi)}
