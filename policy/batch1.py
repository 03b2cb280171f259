"""The BRNN actor at batch 1 in numpy: the flight path of :class:`~policy.learned.LearnedPolicy`.

Why hand-written (the team prefers libraries): at batch 1 on a five-pursuer team the
torch path (:func:`~policy.obs.build_observations`, the GRU/MLP actor of
:mod:`policy.networks`, :func:`~policy.action_head.unit_to_action`) is some 150 torch
ops of a few hundred floats each, and its time is torch's per-op dispatch, not
arithmetic: about 2.3 ms on a quiet host against the 1.5 ms budget of a whole control
tick (issue 11). ``torch.jit.trace`` (with or without ``torch.jit.freeze``) of the
actor was within the noise of eager torch (1.96 against 2.12 ms, then 2.67 against
2.07 ms for the whole ``act``), ``torch.set_flush_denormal`` changed nothing. In
numpy the three stages take about 0.55x torch's time in bench/bench_tick.py (numpy's
own per-call cost and its ``tanh`` are what is left; BENCHMARKS.md, issue 11).
This module is only that: the observation (float64, from
the same state), the actor's forward with weights copied once from the loaded torch
module, and the action head; the torch path stays the training and evaluation path
and the reference, ``tests/test_policy_batch1.py`` checks the two against each other
(float32 tolerance) on random states with inactive pursuers, captured evaders and
missing slots.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from torch import nn

from policy.obs import ObsSpec
from swarmcore.kinematics import VehicleLimits

__all__ = ["Batch1Actor", "observations_np", "unit_to_action_np"]


def _sorted_slots(raw: np.ndarray, present: np.ndarray, n_slots: int) -> np.ndarray:
    """:func:`policy.obs._sorted_slots` for one team, on ``raw`` ``(Np, M, 8)`` rows of
    relative position, distance, relative velocity and presence: nearest first, absent
    last, zero-padded (absent) to ``n_slots`` rows."""
    key = np.where(present, raw[..., 3], math.inf)
    order = np.argsort(key, axis=-1, kind="stable")[:, :n_slots]
    out = np.take_along_axis(raw, order[..., None], 1)
    missing = n_slots - order.shape[-1]
    if missing > 0:
        out = np.concatenate((out, np.zeros((raw.shape[0], missing, raw.shape[2]))), 1)
    return out


def _relative(
    pos: np.ndarray, vel: np.ndarray, p_pos: np.ndarray, p_vel: np.ndarray, present: np.ndarray
) -> np.ndarray:
    """``(Np, M, 8)``: each other's position and distance, velocity, presence from each pursuer."""
    rel_p = pos[None, :, :] - p_pos[:, None, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", rel_p, rel_p))
    rel_v = vel[None, :, :] - p_vel[:, None, :]
    return np.concatenate((rel_p, dist[..., None], rel_v, present[..., None]), -1)


def observations_np(
    p_pos: np.ndarray,
    p_vel: np.ndarray,
    p_rpy: np.ndarray,
    p_active: np.ndarray,
    e_pos: np.ndarray,
    e_vel: np.ndarray,
    e_active: np.ndarray,
    spec: ObsSpec,
) -> np.ndarray:
    """``(Np, F)`` float64 observations of one team: :func:`policy.obs.build_observations`."""
    n_p = p_pos.shape[0]
    pos_s, vel_s = spec.pos_scale_m, spec.vel_scale_m_s
    radial = np.sqrt(p_pos[:, 0] ** 2 + p_pos[:, 1] ** 2)[:, None]
    own = np.concatenate((p_pos, p_rpy[:, :2], p_vel, radial), 1)
    own = (own - _own_offset(spec)) / _own_scale(spec)
    own = np.concatenate((own, np.ones((n_p, 1))), 1)

    # Allies: x, y, z, d, vx, vy, vz scaled, then all but "present" masked by it.
    scale = np.array([pos_s] * 4 + [vel_s] * 3 + [1.0])
    ally_ok = p_active[None, :] & ~np.eye(n_p, dtype=bool)
    allies = _sorted_slots(_relative(p_pos, p_vel, p_pos, p_vel, ally_ok), ally_ok,
                           spec.n_ally_slots)  # fmt: skip
    allies = (allies / scale * allies[..., 7:]).reshape(n_p, -1)

    e_ok = np.broadcast_to(e_active[None, :], (n_p, e_pos.shape[0]))
    ev = _sorted_slots(_relative(e_pos, e_vel, p_pos, p_vel, e_ok), e_ok, spec.n_evader_slots)
    e_rel, e_d, pf = ev[..., :3], ev[..., 3:4], ev[..., 7:]
    abs_e = e_rel[..., :2] + p_pos[:, None, :2]  # the evader's own position, for its radial
    e_r = np.sqrt(abs_e[..., 0] ** 2 + abs_e[..., 1] ** 2)[..., None]
    evaders = np.concatenate(
        (
            ev[..., :4] / pos_s,
            e_rel / np.maximum(e_d, 1e-6),
            np.exp(-e_d / spec.near_scale_m),
            ev[..., 4:7] / vel_s,
            e_r / pos_s,
        ),
        -1,
    )
    evaders = np.concatenate((evaders * pf, pf), -1).reshape(n_p, -1)
    obs = np.concatenate((own, allies, evaders), 1)
    return obs * p_active[:, None]


def _own_offset(spec: ObsSpec) -> np.ndarray:
    return np.array([0.0, 0.0, spec.alt_mid_m] + [0.0] * 6)


def _own_scale(spec: ObsSpec) -> np.ndarray:
    p, v, a = spec.pos_scale_m, spec.vel_scale_m_s, spec.angle_scale_rad
    return np.array([p, p, spec.alt_half_m, a, a, v, v, v, p])


def unit_to_action_np(unit: np.ndarray, limits: VehicleLimits, head: str) -> np.ndarray:
    """:func:`policy.action_head.unit_to_action` for ``(Np, 3)`` numpy outputs."""
    b = limits.bounds
    unit = np.clip(unit, -1.0, 1.0)
    if head == "angles":
        low, high = np.array(b.low()), np.array(b.high())
        return low + 0.5 * (unit + 1.0) * (high - low)
    t = unit * limits.n_max
    tz = t[:, 2] + 1.0
    norm = np.maximum(np.sqrt(t[:, 0] ** 2 + t[:, 1] ** 2 + tz**2), 1e-6)
    theta = np.clip(np.arcsin(np.clip(tz / norm, -1.0, 1.0)), b.theta_min_rad, b.theta_max_rad)
    psi = np.arctan2(t[:, 1], t[:, 0])
    n = np.maximum(norm, tz / np.maximum(np.sin(theta), 1e-6))
    return np.stack((theta, psi, np.clip(n, b.n_min, b.n_max)), -1)


def _linears(seq: nn.Module) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(W.T, b)`` of each ``nn.Linear`` of an :func:`policy.networks.mlp`, float32."""
    return [
        (m.weight.detach().float().numpy().T.copy(), m.bias.detach().float().numpy().copy())
        for m in seq.modules()
        if isinstance(m, nn.Linear)
    ]


def _mlp(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    for k, (w, b) in enumerate(layers):
        x = x @ w + b
        if k < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))  # numpy's exp is several times cheaper than its tanh


class Batch1Actor:
    """A :class:`~policy.networks.BRNNActor`'s forward on one team, ``(N, F) -> (N, 3)``.

    Weights are copied from the module when this is built (a later change of the
    module's parameters is not seen: LearnedPolicy's actor is frozen) and the forward is
    float32, the torch actor's own precision: weights whose products overflow float32
    give NaN here as in torch (the hot-swap trial inference refuses them), where float64
    would hide it.
    """

    def __init__(self, actor: nn.Module) -> None:
        net: Any = actor.net  # a BRNNActor's _AgentGRU
        self.encoder = _linears(net.encoder)
        self.head = _linears(net.head)
        gru = net.gru
        if gru.num_layers != 1 or not gru.bidirectional or not gru.batch_first:
            raise ValueError("Batch1Actor: a one-layer bidirectional GRU is expected")
        self.hidden = int(gru.hidden_size)

        def param(name: str) -> np.ndarray:
            return np.stack(
                [
                    getattr(gru, f"{name}_l0{sfx}").detach().float().numpy()
                    for sfx in ("", "_reverse")
                ]
            )

        w_ih = param("weight_ih")  # (2, 3H, in): gates r, z, n
        self.w_ih = np.concatenate((w_ih[0].T, w_ih[1].T), 1)  # (in, 6H): both directions
        self.b_ih = param("bias_ih").reshape(-1)
        w_hh = param("weight_hh")
        hd = self.hidden
        # Block diagonal (2H, 6H): one product steps both directions' hidden states.
        self.w_hh = np.zeros((2 * hd, 6 * hd), dtype=np.float32)
        self.w_hh[:hd, : 3 * hd] = w_hh[0].T
        self.w_hh[hd:, 3 * hd :] = w_hh[1].T
        self.b_hh = param("bias_hh")  # (2, 3H)

    def _gru(self, x: np.ndarray) -> np.ndarray:
        """``(N, 2H)``: both directions' outputs, stepped together (one op for both)."""
        hd, n = self.hidden, x.shape[0]
        gi = (x @ self.w_ih + self.b_ih).reshape(n, 2, 3 * hd)  # every step's input gates
        gi[:, 1] = gi[::-1, 1].copy()  # the reverse direction's step s reads x[n - 1 - s]
        h = np.zeros((2, hd), dtype=np.float32)
        out = np.empty((n, 2, hd), dtype=np.float32)
        for s in range(n):
            gh = (h.reshape(2 * hd) @ self.w_hh).reshape(2, 3 * hd) + self.b_hh
            rz = _sigmoid(gi[s, :, : 2 * hd] + gh[:, : 2 * hd])
            cand = np.tanh(gi[s, :, 2 * hd :] + rz[:, :hd] * gh[:, 2 * hd :])
            h = cand + rz[:, hd:] * (h - cand)  # (1 - z) n + z h
            out[s] = h
        out[:, 1] = out[::-1, 1].copy()
        return out.reshape(n, 2 * hd)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        # Overflow is ignored: a saturated gate's exp overflows to the right 0, and
        # overflowing weights give inf and NaN, which the caller's checks refuse.
        with np.errstate(over="ignore", invalid="ignore"):
            h = np.maximum(_mlp(obs.astype(np.float32), self.encoder), 0.0)
            comm = self._gru(h)
            return np.tanh(_mlp(np.concatenate((h, comm), 1), self.head))
