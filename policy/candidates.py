"""Many candidates of one actor as one batched call: what an ES generation flies.

:class:`FlatActor` holds an actor's parameters as one vector (the ES search space) and
flies ``C`` parameter vectors at once on ``(C, B, N, F)`` observations: the BRNN as batched
matrix products over parameters laid out once a generation (:func:`brnn_prepare`,
:func:`brnn_forward_many`; ``nn.GRU`` has no ``vmap`` rule), other actors through
``torch.func.vmap``. Given which episodes still run, each call computes only those
(:meth:`FlatActor.forward_prepared`), and :meth:`FlatActor.act` builds the observations of
those episodes only, from the world's state: most of a 5v2 generation's episode-steps are
of episodes that have ended. Both the pursuers' ES (``policy.es``) and the pursuer rounds
of co-evolution (``policy.evader_es``) fly their candidates through it.

A candidate's actions do not depend on which other candidates or episodes share its call
(every operation is per candidate and per episode, and a matrix product's row does not
depend on how many rows it has once it has :data:`MIN_ROWS`), so an ES generation gives
the same bits however its population is cut (``tests/test_policy_es_ray.py``).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call, vmap

from policy.networks import BRNNActor
from policy.obs import ObsSpec, build_observations
from swarmcore.world import TeamState

__all__ = ["MIN_ROWS", "FlatActor", "brnn_forward_many", "brnn_prepare", "running_rows"]

#: The fewest episodes a candidate's actor call computes (``FlatActor.forward_prepared``):
#: a product of fewer rows may take another kernel whose rounding differs (MKL here: below
#: 4 rows), and then a candidate's actions would depend on how many episodes its slice of
#: the population still flies.
MIN_ROWS = 8


_LAYERS = ("net.encoder.0", "net.encoder.2", "net.head.0", "net.head.2")
_GRU = (("fwd", ""), ("bwd", "_reverse"))


def _t(w: torch.Tensor) -> torch.Tensor:
    """``(C, out, in)`` weights as ``(C, in, out)``, contiguous: a batched product with a
    transposed operand runs at half the speed here."""
    return w.transpose(1, 2).contiguous()


def brnn_prepare(p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """:class:`BRNNActor` parameters of ``C`` candidates (each ``(C, *shape)``), laid out
    once per generation for :func:`brnn_forward_many`: every weight transposed and
    contiguous, every bias ``(C, 1, out)``, and the rows of the GRU's candidate gate ``n``
    doubled, because ``tanh(x) = 2 sigmoid(2 x) - 1`` and this build's ``tanh`` costs
    three ``sigmoid``s."""
    q = {}
    for name in _LAYERS:
        q[name + ".w"], q[name + ".b"] = _t(p[name + ".weight"]), p[name + ".bias"].unsqueeze(1)
    hidden = p["net.gru.weight_hh_l0"].shape[-1]
    scale = torch.ones(3 * hidden, dtype=p["net.gru.bias_hh_l0"].dtype)
    scale[2 * hidden :] = 2.0  # gates r, z, n as PyTorch orders them
    for d, sfx in _GRU:
        for part in ("ih", "hh"):
            w, b = p[f"net.gru.weight_{part}_l0{sfx}"], p[f"net.gru.bias_{part}_l0{sfx}"]
            q[f"{part}_{d}.w"] = _t(w * scale.unsqueeze(1))
            q[f"{part}_{d}.b"] = (b * scale).unsqueeze(1)
    return q


def _linear(x: torch.Tensor, q: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    """``(C, M, in)`` rows through each candidate's own layer: ``(C, M, out)``."""
    return torch.baddbmm(q[name + ".b"], x, q[name + ".w"])


def brnn_forward_many(q: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """``BRNNActor.forward`` of ``C`` candidates at once: ``q`` from :func:`brnn_prepare`,
    ``(C, B, N, F)`` observations -> ``(C, B, N, 3)``.

    Batched products with the bias fused in; rows agent-major, so agent ``k``'s input
    gates of every episode are one strided block. ``vmap`` of ``nn.GRU``-like operations
    (its first version) did the same arithmetic 1.3-1.6x slower: transposed weights, a
    bias added after each product, ``tanh``.
    """
    c, b, n_agents, n_feat = obs.shape
    x = obs.transpose(1, 2).reshape(c, n_agents * b, n_feat)
    h = torch.relu(_linear(x, q, "net.encoder.0"))
    h = torch.relu(_linear(h, q, "net.encoder.2"))
    hidden = q["hh_fwd.w"].shape[1]
    two_h = 2 * hidden
    comm = [h]
    for d, _sfx in _GRU:
        gi = _linear(h, q, f"ih_{d}").view(c, n_agents, b, 3 * hidden)
        state = obs.new_zeros(c, b, hidden)
        out = [state] * n_agents
        for k in range(n_agents) if d == "fwd" else range(n_agents - 1, -1, -1):
            gh, gi_k = _linear(state, q, f"hh_{d}"), gi[:, k]
            rz = torch.sigmoid(gi_k[..., :two_h] + gh[..., :two_h])
            # tanh of the gate, its rows doubled by brnn_prepare: 2 sigmoid(2 x) - 1.
            cand = torch.sigmoid(gi_k[..., two_h:] + rz[..., :hidden] * gh[..., two_h:])
            cand = cand.mul_(2.0).sub_(1.0)
            state = cand + rz[..., hidden:] * (state - cand)  # (1 - z) n + z h
            out[k] = state
        comm.append(torch.stack(out, dim=1).view(c, n_agents * b, hidden))
    y = torch.relu(_linear(torch.cat(comm, dim=-1), q, "net.head.0"))
    y = torch.tanh(_linear(y, q, "net.head.2"))
    return y.view(c, n_agents, b, -1).transpose(1, 2)


class FlatActor:
    """An actor's parameters as one vector, and the batched forward of many such vectors."""

    def __init__(self, actor: nn.Module) -> None:
        self.actor = actor
        self.names = [n for n, _ in actor.named_parameters()]
        self.shapes = [p.shape for _, p in actor.named_parameters()]
        self.sizes = [p.numel() for _, p in actor.named_parameters()]
        self._brnn = isinstance(actor, BRNNActor)
        if not self._brnn:

            def fwd(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
                return functional_call(actor, p, (obs,))

            self._vmapped = vmap(fwd)

    def vector(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.actor.parameters()]).clone()

    def unflatten(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """``(..., D)`` -> name -> ``(..., *shape)``."""
        parts = flat.split(self.sizes, dim=-1)
        lead = flat.shape[:-1]
        return {
            n: t.reshape(*lead, *s) for n, t, s in zip(self.names, parts, self.shapes, strict=True)
        }

    def load(self, flat: torch.Tensor) -> None:
        with torch.no_grad():
            for p, t in zip(self.actor.parameters(), flat.split(self.sizes), strict=True):
                p.copy_(t.view_as(p))

    def prepare(self, flats: torch.Tensor) -> dict[str, torch.Tensor]:
        """``(C, D)`` parameter vectors laid out for :meth:`forward_prepared` (once per
        generation: the same candidates fly every step of it)."""
        params = self.unflatten(flats)
        return brnn_prepare(params) if self._brnn else params

    def forward_many(
        self, flats: torch.Tensor, obs: torch.Tensor, running: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(C, D)`` parameter vectors and ``(C, B, N, F)`` observations -> ``(C, B, N, 3)``
        (:meth:`prepare`, then :meth:`forward_prepared`)."""
        return self.forward_prepared(self.prepare(flats), obs, running)

    def forward_prepared(
        self,
        prepared: dict[str, torch.Tensor],
        obs: torch.Tensor,
        running: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`forward_many` of :meth:`prepare`'s parameters.

        ``running`` ``(C, B)``: only these episodes need actions (the others are zeros).
        Each candidate's running episodes are flown first and the rest cut off, at the
        most any candidate has running (at least :data:`MIN_ROWS`), so a generation's
        tail, where most episodes have ended, costs what its running ones cost.
        """
        if running is None or (rows := running_rows(running)) is None:
            many = brnn_forward_many if self._brnn else self._vmapped
            return many(prepared, obs)
        picked = rows.view(*rows.shape, 1, 1).expand(-1, -1, *obs.shape[2:])
        return self.forward_rows(prepared, torch.gather(obs, 1, picked), rows, running)

    def act(
        self,
        prepared: dict[str, torch.Tensor],
        state: TeamState,
        running: torch.Tensor,
        spec: ObsSpec,
    ) -> torch.Tensor:
        """The unit actions ``(C * B, N, 3)`` of :meth:`prepare`'s ``C`` candidates on a
        world of ``C`` copies of ``B`` episodes (``state``, ``running`` ``(C * B,)``):
        observations built and actions computed for each candidate's running rows only
        (:func:`running_rows`), zeros for the ended episodes."""
        c = next(iter(prepared.values())).shape[0]
        run = running.view(c, -1)
        rows = running_rows(run)
        if rows is None:
            obs = build_observations(state, spec)
            return self.forward_prepared(prepared, obs.view(c, -1, *obs.shape[1:])).flatten(0, 1)
        first = torch.arange(c, device=rows.device).unsqueeze(1) * run.shape[1]
        obs = build_observations(state.rows((rows + first).view(-1)), spec)
        obs_rows = obs.view(*rows.shape, *obs.shape[1:])
        return self.forward_rows(prepared, obs_rows, rows, run).flatten(0, 1)

    def forward_rows(
        self,
        prepared: dict[str, torch.Tensor],
        obs_rows: torch.Tensor,
        rows: torch.Tensor,
        running: torch.Tensor,
    ) -> torch.Tensor:
        """The actions ``(C, B, N, 3)`` of observations built for :func:`running_rows`'s
        episodes only: ``obs_rows`` ``(C, K, N, F)`` are episodes ``rows`` ``(C, K)`` of
        each candidate; every other episode's actions, and the padding's, are zeros.
        A caller that builds the observations of those rows only (``fly_candidates``)
        saves their cost for the ended episodes too."""
        many = brnn_forward_many if self._brnn else self._vmapped
        unit = many(prepared, obs_rows)
        out = unit.new_zeros(*running.shape, *unit.shape[2:])
        out.scatter_(1, rows.view(*rows.shape, 1, 1).expand_as(unit), unit)
        return out.masked_fill_(~running.view(*running.shape, 1, 1), 0.0)  # the padding


def running_rows(running: torch.Tensor) -> torch.Tensor | None:
    """The episodes of each candidate that a step computes: ``(C, K)`` indices into
    ``running``'s ``(C, B)`` episodes, each candidate's running ones first (in order) and
    then ended ones as padding, ``K`` the most any candidate has running and at least
    :data:`MIN_ROWS` (or ``B``); None when every episode runs (compute them all)."""
    if bool(running.all()):
        return None
    keep = max(int(running.sum(dim=1).max()), min(MIN_ROWS, running.shape[1]))
    # Running episodes first, in order (a stable sort of "ended"), then ended ones.
    return torch.argsort((~running).to(torch.uint8), dim=1, stable=True)[:, :keep]
