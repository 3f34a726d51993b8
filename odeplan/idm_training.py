"""Training the inverse-dynamics head: labels from the recorded targets, the plans the frozen
world model makes from every frame, and the fit of the MLP (or of several side by side).

The labels are the recorded targets at the grid's times (held after the episode's end),
joint targets relative to the current joint positions, standardised on the training set.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from odeplan.device import resolve_device
from odeplan.exceptions import UsageError
from odeplan.idm import (
    ActionLayout,
    IDMConfig,
    IDMTrainConfig,
    InverseDynamics,
    context_features,
    plan_features,
    proprio,
    save_idm,
)
from odeplan.world import ODEWorld


def labels(actions: np.ndarray, timestamps: np.ndarray, reference: np.ndarray, offsets_s: np.ndarray) -> np.ndarray:
    """Recorded targets at t + offsets for every frame t, the first ``reference.shape[1]``
    values relative to ``reference`` at t (the joint positions by default): (T, L, dim)."""
    t = timestamps[:, None] + offsets_s[None, :]
    out = np.stack([np.interp(t, timestamps, actions[:, d]) for d in range(actions.shape[1])], axis=-1)
    out[..., : reference.shape[1]] -= reference[:, None, :]
    return out.astype(np.float32)


def build_dataset(
    world: ODEWorld, config: IDMConfig, path: str | Path, progress: bool = True, train: IDMTrainConfig | None = None
) -> dict[str, Any]:
    """Inputs, labels and current joint positions of every frame of every episode in ``path``
    (and of the noisy copies ``train`` asks for)."""
    from odeplan.data import EpisodeReader

    reader = EpisodeReader(path)
    layout: ActionLayout | None = None
    xs, ys, ps = [], [], []
    copies = train.obs_noise_copies if train is not None else 0
    noise = dict(train.obs_noise) if train is not None else {}
    rng = np.random.default_rng(train.seed if train is not None else 0)
    for episode in tqdm(reader.episodes(), total=len(reader), desc="plans", disable=not progress):
        if layout is None:
            layout = ActionLayout.of_file(reader.env_args, episode.actions.shape[1], config.proprio_keys[0])
        if episode.actions.shape[1] != layout.dim:
            raise UsageError(f"{path}: actions have {episode.actions.shape[1]} values, its layout says {layout.dim}")
        g = world.tokens({k: v[None] for k, v in episode.goal_or_end().items()})
        missing = [k for k in noise if k not in episode.obs]
        if missing:
            raise UsageError(f"obs_noise names {missing}, which {path} does not record (it has {sorted(episode.obs)})")
        for copy in range(1 + copies):
            obs = episode.obs if copy == 0 else {
                k: v + rng.normal(0.0, noise[k], v.shape) if k in noise else v for k, v in episode.obs.items()
            }  # fmt: skip
            s = world.tokens(obs)
            goals = g.expand(s.shape[0], *g.shape[1:])
            feats, _ = plan_features(world, config, s, goals)
            seen = context_features(config, s, goals)  # the plan's columns follow these (bc: no plan)
            context = feats.shape[1] if config.mode == "bc" else sum(t.shape[1] for t in seen)
            p = proprio(obs, config.proprio_keys)
            xs.append(np.concatenate([feats.cpu().numpy(), p], axis=1))
            ps.append(p)
            ref = layout.reference(obs)
            ys.append(labels(episode.actions, episode.timestamps, ref, config.taus * world.horizon_s))
    if layout is None:
        raise UsageError(f"{path} holds no episodes")
    return {"x": np.concatenate(xs), "y": np.concatenate(ys), "proprio": np.concatenate(ps),
            "layout": dataclasses.asdict(layout), "plan_columns": (context, feats.shape[1])}  # fmt: skip


def train_idm(
    world: ODEWorld,
    world_dir: str | Path,
    data: str | Path,
    out: str | Path,
    config: IDMConfig,
    train: IDMTrainConfig,
    progress: bool = True,
) -> dict[str, float]:
    """Train a head on ``data`` with ``world`` frozen; writes ``<out>/checkpoint`` and ``<out>/log.csv``."""
    out = Path(out)
    world.method, world.step = config.method, config.step
    device = resolve_device(train.device)
    world.to(device)
    dataset = build_dataset(world, config, data, progress, train)
    x, y = torch.from_numpy(dataset["x"]), torch.from_numpy(dataset["y"])
    n_proprio = dataset["proprio"].shape[1]
    stats = {
        "in_mean": x.mean(0).numpy(),
        "in_std": torch.where(x.std(0) < 1e-3, 1.0, x.std(0)).numpy(),  # never varied: unit std, not amplified
        "out_mean": y.mean(0).numpy(),
        "out_std": y.std(0).clamp_min(1e-3).numpy(),
        "proprio_mean": dataset["proprio"].mean(0),
        "proprio_std": np.maximum(dataset["proprio"].std(0), 1e-3),
    }
    torch.manual_seed(train.seed)
    net = InverseDynamics(config, x.shape[1], stats, ActionLayout(**dataset["layout"])).to(device)
    x, y = x.to(device), y.to(device)
    target = (y - net.out_mean) / net.out_std
    held = torch.zeros(len(x), dtype=torch.bool)
    held[torch.randperm(len(x))[: max(1, len(x) // 20)]] = True
    held = held.to(device)
    xt, yt, xv, yv = x[~held], target[~held], x[held], target[held]
    opt = torch.optim.AdamW(net.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    # one cycle: warm-up over 5 % of the steps (at least 2), then cosine annealing
    pct = max(0.05, 2.0 / train.steps)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=train.lr, total_steps=train.steps, pct_start=pct)
    noise = torch.zeros(x.shape[1], device=device)
    noise[-n_proprio:] = train.proprio_noise * net.in_std[-n_proprio:]
    first, end = dataset["plan_columns"]  # the world model's part of the input (none for bc)
    plan_mean = net.in_mean[first:end]
    gen = torch.Generator().manual_seed(train.seed)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows = []
    loss = torch.tensor(0.0)
    for step in tqdm(range(1, train.steps + 1), desc=f"train-idm {config.mode}", disable=not progress):
        terms = []
        for k in range(config.members):  # each member its own minibatch and noise, from one stream
            idx = torch.randint(len(xt), (train.batch,), generator=gen).to(device)  # drawn on the host
            xb = xt[idx] + noise * torch.randn(train.batch, x.shape[1], generator=gen).to(device)
            if train.plan_dropout > 0 and end > first:  # the plan hidden: its training mean
                hide = (torch.rand(train.batch, generator=gen) < train.plan_dropout).to(device)
                xb[hide, first:end] = plan_mean
            terms.append(nn.functional.mse_loss(net.member(k, xb), yt[idx]))
        loss = terms[0] if len(terms) == 1 else torch.stack(terms).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 100 == 0 or step == train.steps:
            with torch.no_grad():
                val = float(nn.functional.mse_loss(net(xv), yv))
            rows.append({"step": step, "loss": loss.item(), "val": val, "seconds": time.perf_counter() - start})
    with (out / "log.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["step", "loss", "val", "seconds"])
        writer.writeheader()
        writer.writerows(rows)
    save_idm(net, out / "checkpoint", world_dir, train)
    return {"train_loss": loss.item(), "val_loss": rows[-1]["val"], "samples": float(len(x))}
