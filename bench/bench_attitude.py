"""Heading held vs heading = thrust azimuth: how well a multirotor follows the setpoints.

Flies whole engagements through the MAVLink loop against the embedded mock on the
lockstep clock (``--dynamics multirotor`` by default: attitude under a rate-limited
controller with a yaw slew limit), once with the controller's old mapping (the
setpoint's yaw is the thrust azimuth, ``heading_mode = "thrust"``) and once with the
heading held (the default), same seeds, same policy. Per tick and streamed pursuer it
compares the thrust direction the previous tick commanded with the body z the vehicle
reports (ATTITUDE, as the bridge's telemetry has it): the attitude tracking error. It
also reports the yaw rate the setpoints ask for, success and capture time.

Usage: ``.venv/bin/python bench/bench_attitude.py [--scenario 3v1-fan] [--seeds 3]
[--policies heuristic,brnn] [--autopilot px4] [--dynamics multirotor]``
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import time
from typing import Any

import numpy as np
import torch

from policy.registry import resolve_policy
from swarmcore.scenario import load_scenario
from swarmctl.embedded import fly_embedded


def _thrust_dir_enu(rpy: np.ndarray) -> np.ndarray:
    """Body z (ENU) of ENU/FLU ZYX Euler angles ``(..., 3)``."""
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    bx, by, bz = np.cos(r) * np.sin(p), -np.sin(r), np.cos(r) * np.cos(p)
    return np.stack((np.cos(y) * bx - np.sin(y) * by, np.sin(y) * bx + np.cos(y) * by, bz), -1)


def _cmd_dir(act: np.ndarray) -> np.ndarray:
    th, ps = act[..., 0], act[..., 1]
    return np.stack((np.cos(th) * np.cos(ps), np.cos(th) * np.sin(ps), np.sin(th)), -1)


async def _one(sc: Any, policy_name: str, seed: int, mode: str, autopilot: str, dyn: str) -> dict:
    errors: list[float] = []
    yaw_rates: list[float] = []
    prev: dict[str, Any] = {}

    def start(bridge: Any, sitl: Any) -> None:
        ctl = bridge.controller
        ctl.heading_mode = mode

        def listen(state: Any, act: torch.Tensor, now: float) -> None:
            if not ctl.engaged:
                return
            a = act.numpy().astype(np.float64)
            active = ctl.team_mask.copy()
            rpy = state.p_rpy[0].numpy().astype(np.float64)
            if "act" in prev:
                got = _thrust_dir_enu(rpy)
                want = _cmd_dir(prev["act"])
                cos = np.clip((got * want).sum(-1), -1.0, 1.0)
                err = np.degrees(np.arccos(cos))
                errors.extend(err[active & prev["active"]].tolist())
                heading = a[:, 1] if mode == "thrust" else np.zeros(len(a))
                dh = np.angle(np.exp(1j * (heading - prev["heading"])))
                yaw_rates.extend(np.degrees(np.abs(dh) / (now - prev["t"])).tolist())
            prev.update(
                act=a,
                active=active,
                t=now,
                heading=a[:, 1] if mode == "thrust" else np.zeros(len(a)),
            )

        ctl.listeners.append(listen)

    t0 = time.perf_counter()
    res = await fly_embedded(
        sc,
        resolve_policy(policy_name, sc),
        seed=seed,
        speedup="max",
        autopilot=autopilot,  # type: ignore[arg-type]
        dynamics=dyn,  # type: ignore[arg-type]
        on_start=start,
    )
    caps = [e["captured_at_s"] for e in res.evaders if e.get("captured_at_s")]
    return {
        "ok": res.outcome == "captured",
        "t": max(caps) if res.outcome == "captured" else None,
        "errors": errors,
        "yaw_rates": yaw_rates,
        "wall_s": time.perf_counter() - t0,
    }


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else math.nan


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="3v1-fan")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed0", type=int, default=500)
    ap.add_argument("--policies", default="heuristic,brnn")
    ap.add_argument("--autopilot", default="px4", choices=["px4", "ardupilot"])
    ap.add_argument("--dynamics", default="multirotor", choices=["multirotor", "pointmass"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    sc = load_scenario(args.scenario)
    print(
        f"{args.scenario}, {args.autopilot} mock, {args.dynamics} dynamics, lockstep, seeds "
        f"{args.seed0}..{args.seed0 + args.seeds - 1}; tracking error: commanded thrust "
        "direction vs the body z reported one tick later (deg)"
    )
    print(
        f"{'policy':10} {'heading':8} {'success':>8} {'t_cap s':>8} {'err p50':>8} "
        f"{'err p95':>8} {'>10 deg':>8} {'yaw sp p95 deg/s':>17} {'wall s':>7}"
    )
    for pol in args.policies.split(","):
        for mode in ("thrust", "hold"):
            runs = [
                await _one(sc, pol, args.seed0 + k, mode, args.autopilot, args.dynamics)
                for k in range(args.seeds)
            ]
            errs = [e for r in runs for e in r["errors"]]
            yaws = [y for r in runs for y in r["yaw_rates"]]
            times = [r["t"] for r in runs if r["t"] is not None]
            share = 100.0 * sum(e > 10.0 for e in errs) / max(len(errs), 1)
            print(
                f"{pol:10} {mode:8} {sum(r['ok'] for r in runs):>4}/{len(runs):<3} "
                f"{statistics.mean(times) if times else math.nan:8.1f} {_pct(errs, 50):8.1f} "
                f"{_pct(errs, 95):8.1f} {share:7.1f}% {_pct(yaws, 95):17.0f} "
                f"{sum(r['wall_s'] for r in runs):7.1f}"
            )


if __name__ == "__main__":
    asyncio.run(main())
