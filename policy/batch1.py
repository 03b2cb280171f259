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

import functools
import math
from typing import Any

import numpy as np
from torch import nn

from policy.obs import ObsSpec
from swarmcore.kinematics import VehicleLimits

__all__ = ["Batch1Actor", "observations_np", "unit_to_action_np"]


class _Layout:
    """What :func:`observations_np` keeps per team size and slot count.

    The observation reads one table of entities: the pursuers (the allies; self is
    among them, never present), then absent padding so that the group has at least its
    ``n_ally`` slots, then the evaders and their padding. Absent rows sort last and are
    masked to zeros, which is what the torch path's zero padding of missing slots is.
    """

    def __init__(self, n_p: int, n_e: int, n_ally: int, n_evader: int) -> None:
        pad_a, pad_e = max(0, n_ally - n_p), max(0, n_evader - n_e)
        self.m_a = n_p + pad_a  # the allies' columns
        m = self.m_a + n_e + pad_e
        self.zeros_a, self.zeros_e = np.zeros((pad_a, 3)), np.zeros((pad_e, 3))
        self.false_a, self.false_e = np.zeros(pad_a, bool), np.zeros(pad_e, bool)
        self.not_self = np.ones((n_p, m), dtype=bool)
        self.not_self[:, :n_p] = ~np.eye(n_p, dtype=bool)
        self.rows = np.arange(n_p)[:, None]


@functools.lru_cache(maxsize=64)
def _layout(n_p: int, n_e: int, n_ally: int, n_evader: int) -> _Layout:
    return _Layout(n_p, n_e, n_ally, n_evader)


@functools.lru_cache(maxsize=16)
def _scales(spec: ObsSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The own block's offset and inverse scale (its last column the constant 1), and
    an ally slot's inverse scale (presence last, unscaled)."""
    p, v, a = 1.0 / spec.pos_scale_m, 1.0 / spec.vel_scale_m_s, 1.0 / spec.angle_scale_rad
    own_off = np.array([0.0, 0.0, spec.alt_mid_m] + [0.0] * 7)
    own_inv = np.array([p, p, 1.0 / spec.alt_half_m, a, a, v, v, v, p, 1.0])
    ally_inv = np.array([p] * 4 + [v] * 3 + [1.0])
    return own_off, own_inv, ally_inv


def observations_np(
    p_pos: np.ndarray,
    p_vel: np.ndarray,
    p_rpy: np.ndarray,
    p_active: np.ndarray,
    e_pos: np.ndarray,
    e_vel: np.ndarray,
    e_active: np.ndarray,
    spec: ObsSpec,
    e_vel_avg: np.ndarray | None = None,
) -> np.ndarray:
    """``(Np, F)`` float64 observations of one team: :func:`policy.obs.build_observations`.

    Written for numpy's per-call cost, which is all of its time at this size: one
    entity table, one relative-state array, one gather of the sorted slots, every block
    written into the output in place (some 40 numpy calls, where a call is a few
    microseconds). ``e_vel_avg``: the evaders' averaged velocity, which an observation
    with a velocity memory reads (``policy.memory``).
    """
    n_p = p_pos.shape[0]
    na, nes = spec.n_ally_slots, spec.n_evader_slots
    lay = _layout(n_p, e_pos.shape[0], na, nes)
    own_off, own_inv, ally_inv = _scales(spec)
    ent_p = np.concatenate((p_pos, lay.zeros_a, e_pos, lay.zeros_e))  # padding may be empty
    memory = spec.vel_memory_s > 0
    if memory and e_vel_avg is None:
        raise ValueError(
            f"this observation reads the evaders' velocity averaged over "
            f"{spec.vel_memory_s:g} s: give e_vel_avg"
        )
    ent_v = np.concatenate((p_vel, lay.zeros_a, e_vel, lay.zeros_e))
    ent_ok = np.concatenate((p_active, lay.false_a, e_active, lay.false_e))
    radial = np.hypot(ent_p[:, 0], ent_p[:, 1])
    present = ent_ok & lay.not_self  # (Np, M): another active pursuer, an active evader

    # Every entity from every pursuer: relative position, distance, velocity, presence.
    raw = np.empty((n_p, ent_p.shape[0], 11 if memory else 8))
    np.subtract(ent_p, p_pos[:, None], out=raw[..., :3])
    np.subtract(ent_v, p_vel[:, None], out=raw[..., 4:7])
    if e_vel_avg is not None and memory:  # the evaders' averaged velocity (allies: unused)
        ent_a = np.concatenate((p_vel, lay.zeros_a, e_vel_avg, lay.zeros_e))
        np.subtract(ent_a, p_vel[:, None], out=raw[..., 8:11])
    rel_p = raw[..., :3]
    np.sqrt(np.einsum("ijk,ijk->ij", rel_p, rel_p), out=raw[..., 3])
    raw[..., 7] = present
    key = np.where(present, raw[..., 3], math.inf)
    m_a = lay.m_a
    order = np.concatenate(
        (
            np.argsort(key[:, :m_a], axis=1, kind="stable")[:, :na],
            np.argsort(key[:, m_a:], axis=1, kind="stable")[:, :nes] + m_a,
        ),
        1,
    )
    slots = raw[lay.rows, order]  # (Np, na + nes, 8), nearest first in each group

    obs = np.empty((n_p, spec.n_features))
    own = obs[:, :10]
    own[:, :3], own[:, 3:5], own[:, 5:8] = p_pos, p_rpy[:, :2], p_vel
    own[:, 8], own[:, 9] = radial[:n_p], 1.0
    own -= own_off
    own *= own_inv

    allies = obs[:, 10 : 10 + 8 * na].reshape(n_p, na, 8, copy=False)
    np.multiply(slots[:, :na, :8], ally_inv, out=allies)
    allies[..., :7] *= allies[..., 7:]

    ev = slots[:, na:]
    pf, e_d = ev[..., 7:8], ev[..., 3:4]
    evaders = obs[:, 10 + 8 * na :].reshape(n_p, nes, len(spec.evader_features), copy=False)
    np.multiply(ev[..., :4], 1.0 / spec.pos_scale_m, out=evaders[..., :4])
    np.divide(ev[..., :3], np.maximum(e_d, 1e-6), out=evaders[..., 4:7])
    np.exp(e_d * (-1.0 / spec.near_scale_m), out=evaders[..., 7:8])
    np.multiply(ev[..., 4:7], 1.0 / spec.vel_scale_m_s, out=evaders[..., 8:11])
    np.multiply(radial[order[:, na:]], 1.0 / spec.pos_scale_m, out=evaders[..., 11])
    evaders[..., :12] *= pf
    evaders[..., 12:13] = pf
    if memory:
        np.multiply(ev[..., 8:11], pf * (1.0 / spec.vel_scale_m_s), out=evaders[..., 13:16])
    obs *= p_active[:, None]
    return obs


def unit_to_action_np(unit: np.ndarray, limits: VehicleLimits, head: str) -> np.ndarray:
    """:func:`policy.action_head.unit_to_action` for ``(Np, 3)`` numpy outputs."""
    b = limits.bounds
    unit = np.minimum(np.maximum(unit, -1.0), 1.0)
    if head == "angles":
        low, high = np.array(b.low()), np.array(b.high())
        return low + 0.5 * (unit + 1.0) * (high - low)
    t = unit * limits.n_max
    tx, ty = t[:, 0], t[:, 1]
    tz = t[:, 2] + 1.0
    norm = np.maximum(np.hypot(np.hypot(tx, ty), tz), 1e-6)
    out = np.empty_like(t)
    theta = np.arcsin(np.minimum(np.maximum(tz / norm, -1.0), 1.0))
    np.minimum(np.maximum(theta, b.theta_min_rad), b.theta_max_rad, out=out[:, 0])
    np.arctan2(ty, tx, out=out[:, 1])
    n = np.maximum(norm, tz / np.maximum(np.sin(out[:, 0]), 1e-6))
    np.minimum(np.maximum(n, b.n_min), b.n_max, out=out[:, 2])
    return out


def _linears(seq: nn.Module) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(W.T, b)`` of each ``nn.Linear`` of an :func:`policy.networks.mlp`, float32."""
    return [
        (m.weight.detach().float().numpy().T.copy(), m.bias.detach().float().numpy().copy())
        for m in seq.modules()
        if isinstance(m, nn.Linear)
    ]


def _mlp(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    last = len(layers) - 1
    for k, (w, b) in enumerate(layers):
        x = x @ w
        x += b
        if k < last:
            np.maximum(x, 0.0, out=x)
    return x


class Batch1Actor:
    """A :class:`~policy.networks.BRNNActor`'s forward on one team, ``(N, F) -> (N, 3)``.

    Weights are copied from the module when this is built (a later change of the
    module's parameters is not seen: LearnedPolicy's actor is frozen) and the forward is
    float32, the torch actor's own precision: weights whose products overflow float32
    give NaN here as in torch (the hot-swap trial inference refuses them), where float64
    would hide it.

    The bidirectional GRU steps both directions at once, its gates laid out
    ``[r_fwd r_bwd | z_fwd z_bwd | n_fwd n_bwd]`` (``H`` each) so that a step is one
    product of ``[h_fwd h_bwd 1]`` with a ``(2H + 1, 6H)`` matrix (block diagonal, the
    recurrent biases its last row) and ten in-place element-wise calls; the backward
    direction's input gates are read from the reversed sequence. The gates' sigmoid is
    ``(1 + tanh(x / 2)) / 2``, the halves folded into the weights (exact in binary
    floating point): one ``tanh`` for both gates of both directions.
    """

    def __init__(self, actor: nn.Module) -> None:
        net: Any = actor.net  # a BRNNActor's _AgentGRU
        self.encoder = _linears(net.encoder)
        self.head = _linears(net.head)
        gru = net.gru
        if gru.num_layers != 1 or not gru.bidirectional or not gru.batch_first:
            raise ValueError("Batch1Actor: a one-layer bidirectional GRU is expected")
        hd = self.hidden = int(gru.hidden_size)

        def param(name: str, d: int) -> np.ndarray:
            sfx = "_reverse" if d else ""
            return getattr(gru, f"{name}_l0{sfx}").detach().float().numpy()

        n_in = int(gru.input_size)
        self.w_ih = np.zeros((n_in, 6 * hd), dtype=np.float32)
        self.b_ih = np.zeros(6 * hd, dtype=np.float32)
        self.w_hh = np.zeros((2 * hd + 1, 6 * hd), dtype=np.float32)
        for d in (0, 1):  # torch's rows per direction: gates r, z, n of H each
            w_ih, w_hh = param("weight_ih", d), param("weight_hh", d)
            b_ih, b_hh = param("bias_ih", d), param("bias_hh", d)
            for g in range(3):
                cols = slice((2 * g + d) * hd, (2 * g + d + 1) * hd)
                rows = slice(g * hd, (g + 1) * hd)
                # r and z: x / 2 into the tanh; n's recurrent part: r * gh_n is
                # (1 + tanh) * (gh_n / 2).
                half_in = np.float32(0.5 if g < 2 else 1.0)
                self.w_ih[:, cols] = w_ih[rows].T * half_in
                self.b_ih[cols] = b_ih[rows] * half_in
                self.w_hh[d * hd : (d + 1) * hd, cols] = w_hh[rows].T * np.float32(0.5)
                self.w_hh[2 * hd, cols] = b_hh[rows] * np.float32(0.5)
        self._bwd_gates = np.tile(np.repeat([False, True], hd), 3)  # (6H,)
        self._bwd_out = np.repeat([False, True], hd)  # (2H,)

    def _gru(self, x: np.ndarray) -> np.ndarray:
        """``(N, 2H)``: both directions' outputs, stepped together (one product for both)."""
        hd, n = self.hidden, x.shape[0]
        g_all = x @ self.w_ih
        g_all += self.b_ih
        # Step s: the forward direction reads x[s], the backward one x[n - 1 - s].
        gi = np.where(self._bwd_gates, g_all[::-1], g_all)
        gi_rz, gi_n = gi[:, : 4 * hd], gi[:, 4 * hd :]
        # Row s + 1 of hs is the state after step s; column 2H the constant 1 that
        # multiplies the recurrent biases.
        hs = np.zeros((n + 1, 2 * hd + 1), dtype=np.float32)
        hs[:, -1] = 1.0
        w_hh = self.w_hh
        gh = np.empty(6 * hd, dtype=np.float32)
        gh_rz, gh_n = gh[: 4 * hd], gh[4 * hd :]
        rz = np.empty(4 * hd, dtype=np.float32)
        r2, z2 = rz[: 2 * hd], rz[2 * hd :]  # 2 r and 2 z after the += 1
        t = np.empty(2 * hd, dtype=np.float32)
        for s in range(n):
            h = hs[s, : 2 * hd]
            np.matmul(hs[s], w_hh, out=gh)
            np.add(gi_rz[s], gh_rz, out=rz)
            np.tanh(rz, out=rz)
            rz += 1.0
            gh_n *= r2  # r * gh_n
            gh_n += gi_n[s]
            np.tanh(gh_n, out=gh_n)  # the candidate n
            np.subtract(h, gh_n, out=t)  # h' = (1 - z) n + z h = n + z (h - n)
            t *= z2
            t *= 0.5
            np.add(t, gh_n, out=hs[s + 1, : 2 * hd])
        out = hs[1:, : 2 * hd]
        return np.where(self._bwd_out, out[::-1], out)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        # Overflow is ignored: a saturated gate's exp overflows to the right 0, and
        # overflowing weights give inf and NaN, which the caller's checks refuse.
        with np.errstate(over="ignore", invalid="ignore"):
            h = _mlp(obs.astype(np.float32), self.encoder)
            np.maximum(h, 0.0, out=h)
            comm = self._gru(h)
            return np.tanh(_mlp(np.concatenate((h, comm), 1), self.head))
