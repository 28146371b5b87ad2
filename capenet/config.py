"""Training configuration files (TOML): ``[network]`` → :class:`CapeConfig`, ``[loss]``,
``[optim]``, and optional ``[data]`` / ``[run]`` tables.

A file may start with ``base = "other.toml"`` (relative to the file): it is then that file with
the keys it gives replaced, table by table (``configs/scratch.toml`` is the default configuration
trained from scratch, for the baseline)."""
from __future__ import annotations

import os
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
    warmup_step: float = 2e-3  # lr grows by this much per warm-up epoch (supplementary S1.2)
    decay: float = 0.99
    decay_every: int = 1
    epochs: int = 60
    batch_size: int = 16
    seed: int = 0
    grad_clip: float = 0.0  # 0: off
    final_epochs: float = 0.0  # the last this many (fractional) epochs run at final_lr (0: none, the paper's schedule)
    final_lr: float = 0.0
    # probability that, for one example, the encoder sees another random frame of the same
    # sequence (the same garment instance in another pose) than the frame the decoder must
    # reconstruct from its own pose; 0: always the same frame (the paper). Above 0 the code can
    # only carry what stays fixed along a sequence, so the pose condition must explain the rest.
    encode_other_frame: float = 0.0
    # stop after this many validations (one per epoch) without a better validation error (0: off)
    patience: int = 0
    # L2 penalty fc_l2 · Σ ½‖W‖² on the generator's FC kernels only (capenet.nn.model.fc_kernels),
    # added to the generator's loss: the official code's regulariser (0: off; weight_decay is the
    # other kind, on every parameter through the optimiser)
    fc_l2: float = 0.0
    # the discriminator's real examples: "same" (the generator's batch) or "own" (a batch drawn
    # on its own, from a second permutation of the training frames, as the official code draws it)
    d_real_batch: str = "same"
    # a motion model (network.motion_window_s > 0): the share of training frames decoded with
    # dynamics 0 (the pose-only part alone), so that Dynamics 0 is a good pose-only model
    static_share: float = 0.0
    # start from these weights (an npz of capenet.export --save-weights, e.g. the shipped
    # pose-only model): parameters of the same name and shape are loaded, new ones (the dynamic
    # head) keep their initialisation. Relative to the repository root. "" = from scratch.
    init_weights: str = ""

    def __post_init__(self):
        if not 0.0 <= self.encode_other_frame <= 1.0:
            raise ValueError(f"encode_other_frame is a probability in [0, 1], got {self.encode_other_frame!r}")
        if not 0.0 <= self.static_share < 1.0:
            raise ValueError(f"static_share is a fraction in [0, 1), got {self.static_share!r}")
        if self.d_real_batch not in ("same", "own"):
            raise ValueError(f"d_real_batch must be 'same' or 'own', got {self.d_real_batch!r}")

    def lr_at(self, epoch: float) -> float:
        """Generator learning rate at a (fractional) epoch: linear warm-up from ``lr`` by
        ``warmup_step`` per epoch, then ×``decay`` every ``decay_every`` epochs; the last
        ``final_epochs`` epochs at ``final_lr`` when set."""
        if self.final_epochs and epoch >= self.epochs - self.final_epochs:
            return self.final_lr
        if epoch < self.warmup_epochs:
            return self.lr + self.warmup_step * epoch
        peak = self.lr + self.warmup_step * self.warmup_epochs
        return peak * self.decay ** int((epoch - self.warmup_epochs) // self.decay_every)


@dataclass
class Config:
    network: CapeConfig = field(default_factory=CapeConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    source: str = ""
    raw: dict = field(default_factory=dict)  # the file's tables as read (stored in checkpoints)


def _build(cls, table: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = set(table) - names
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(names)})")
    return cls(**table)


def _read(path: str, seen: tuple = ()) -> dict:
    """The tables of a config file, its ``base`` file's merged under them."""
    real = os.path.realpath(path)
    if real in seen:
        raise ValueError(f"{path}: 'base' files form a cycle")
    with open(path, "rb") as fh:
        d = tomllib.load(fh)
    base = d.pop("base", None)
    if base is None:
        return d
    if not isinstance(base, str):
        raise ValueError(f"{path}: 'base' must be a file name, got {base!r}")
    merged = _read(os.path.join(os.path.dirname(path), base), seen + (real,))
    for name, table in d.items():
        if isinstance(table, dict) and isinstance(merged.get(name), dict):
            merged[name] = {**merged[name], **table}
        else:
            merged[name] = table
    return merged


def load_config(path: str) -> Config:
    return config_from_dict(_read(path), path)


def config_from_dict(d: dict, path: str = "<dict>") -> Config:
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
        raw=d,
    )
