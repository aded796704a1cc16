"""A plain, obviously-correct reference of the paper's optimiser (§III-E) in torch autograd.

One candidate at a time, the unfolded torch model, grasp_stabilizer.shared.model.losses-style formulas written out:
slow, and meant to be. The fast core must make the same choice from the same inputs and noise.
"""

from __future__ import annotations

import copy

import numpy as np
import torch


def l_opt_torch(model, s_t, i_t, s_keep, u_seq, c_loss, c_min, c_adj, T):
    x = torch.cat([s_t, i_t, u_seq.reshape(-1)])[None]
    s_pred = model(x).reshape(T, -1)
    d = s_pred - s_keep[None]
    w = torch.where(d >= 0, torch.ones_like(d), torch.full_like(d, c_loss))
    l_grasp = (w * d * d).sum() / T
    return l_grasp + c_min * (u_seq**2).sum() + c_adj * ((u_seq[:-1] - u_seq[1:]) ** 2).sum()


def reference_step(model, cfg, s_t, i_t, s_keep, u_prev, u_sent, noise):
    """Returns (u_seq, l_opt, l_opt_initial) for one control step."""
    sc = cfg.stabilizer
    T, m = cfg.model.horizon_T, cfg.hand.n_muscles
    lo, hi = cfg.limits.u_min, cfg.limits.u_max
    dt = torch.float64
    model = copy.deepcopy(model).double().eval()
    s_t, i_t, s_keep = (torch.as_tensor(a, dtype=dt) for a in (s_t, i_t, s_keep))
    f = lambda u: l_opt_torch(model, s_t, i_t, s_keep, u, sc.c_loss, sc.c_min, sc.c_adj, T)  # noqa: E731

    candidates = []
    for level in np.linspace(lo, hi, sc.c_const):
        u = np.full((T, m), level)
        u[0] = u_sent
        candidates.append(u)
    shifted = np.concatenate([u_prev[1:], u_prev[-1:]])
    for k in range(sc.c_opt):
        u = shifted + noise[k]
        u[0] = u_sent
        candidates.append(u)
    candidates = [np.clip(u, lo, hi) for u in candidates]
    with torch.no_grad():
        losses = [float(f(torch.as_tensor(u, dtype=dt))) for u in candidates]
    best = int(np.argmin(losses))
    u_opt, l_best = candidates[best], losses[best]
    l_initial = l_best
    for _ in range(sc.c_epoch):
        u_var = torch.as_tensor(u_opt, dtype=dt).clone().requires_grad_(True)
        f(u_var).backward()
        g = u_var.grad.numpy().copy()
        g[0] = 0.0
        norm = np.linalg.norm(g)
        if norm == 0:
            break
        trial = [np.clip(u_opt - gamma * g / norm, lo, hi) for gamma in np.linspace(0, sc.gamma_max, sc.c_batch)]
        with torch.no_grad():
            tl = [float(f(torch.as_tensor(u, dtype=dt))) for u in trial]
        b = int(np.argmin(tl))
        u_opt, l_best = trial[b], tl[b]
    return u_opt, l_best, l_initial
