"""Training configuration files (TOML): ``[network]`` → :class:`CapeConfig`, ``[loss]``,
``[optim]``, and optional ``[data]`` / ``[run]`` tables."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields

from .losses import LossWeights
from .nn.model import CapeConfig


@dataclass
class OptimConfig:
    optimizer: str = "sgd"
    lr: float = 2e-3
    momentum: float = 0.9
    weight_decay: float = 2e-3
    d_lr_scale: float = 0.1
    warmup_epochs: int = 4
    decay: float = 0.99
    decay_every: int = 1
    epochs: int = 60
    batch_size: int = 16
    seed: int = 0


@dataclass
class Config:
    network: CapeConfig = field(default_factory=CapeConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    source: str = ""


def _build(cls, table: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = set(table) - names
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(names)})")
    return cls(**table)


def load_config(path: str) -> Config:
    with open(path, "rb") as fh:
        d = tomllib.load(fh)
    unknown = set(d) - {"network", "loss", "optim", "data", "run"}
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)}")
    return Config(
        network=_build(CapeConfig, d.get("network", {}), f"{path} [network]"),
        loss=_build(LossWeights, d.get("loss", {}), f"{path} [loss]"),
        optim=_build(OptimConfig, d.get("optim", {}), f"{path} [optim]"),
        data=d.get("data", {}),
        run=d.get("run", {}),
        source=path,
    )
