"""Two-stage trainer with checkpoints and resume.

Stage 1 (descriptor): 4 * batch-hard contrastive + equivariance cross-entropy.
Stage 2 (yaw): Mini-SpinNet frozen; random extra yaw on the target; Huber on the
expected index. Adam (lr 1e-3, weight decay 1e-6), learning rate halved on a
fixed schedule. A checkpoint is written every few minutes and at the end of each
stage; ``resume=True`` continues from it, so a long run can be split into pieces.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..io import atomic_write
from ..nn.costnet import CostNet
from ..nn.inference import bf16_autocast
from ..nn.spinnet import MiniSpinNet
from ..nn.weights import resolve_device, save_networks
from ..patches import NUM_AZIMUTH
from .data import PatchPairDataset
from .losses import batch_hard_contrastive, equivariance_cross_entropy, yaw_huber


@dataclass(frozen=True)
class TrainConfig:
    steps_descriptor: int = 4000
    steps_yaw: int = 1500
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-6
    lr_halve_every: int = 1500
    checkpoint_minutes: float = 3.0
    validate_every: int = 250
    val_fraction: float = 0.05
    safe_radius_voxels: float = 4.0  # negatives closer than this (in voxels) to the positive are excluded
    descriptor_weight: float = 4.0
    bf16: bool = False  # CPU bf16 autocast (measure before enabling)
    device: str = "auto"
    seed: int = 0
    num_threads: int | None = None
    # start from these weights instead of a random initialisation ("shipped": the package's weights/bufferx.pt;
    # a path: any file load_networks reads); only for a fresh run: a checkpoint in the workdir wins
    init_weights: str | None = None


@dataclass
class TrainState:
    stage: str = "descriptor"
    step: int = 0
    history: list = field(default_factory=list)  # dicts of step, stage, losses, validation figures


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(n * val_fraction)))
    return order[n_val:], order[:n_val]


def _batch(data: dict[str, torch.Tensor], index: np.ndarray, device: torch.device) -> dict[str, torch.Tensor]:
    idx = torch.from_numpy(index)
    return {k: v[idx].to(device) for k, v in data.items()}


class Trainer:
    def __init__(self, shards: list[Path], workdir: Path, config: TrainConfig = TrainConfig(), log: Callable[[str], None] = print):
        self.cfg = config
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.log = log
        if config.num_threads:
            torch.set_num_threads(config.num_threads)
        self.device = resolve_device(config.device)
        torch.manual_seed(config.seed)
        self.data = PatchPairDataset(shards).data
        self.train_idx, self.val_idx = _split(len(self.data["yaw"]), config.val_fraction, config.seed)
        self.spinnet = MiniSpinNet().to(self.device)
        self.costnet = CostNet().to(self.device)
        if config.init_weights is not None:
            self._load_initial_weights(config.init_weights)
        self.state = TrainState()
        self.rng = np.random.default_rng(config.seed)
        self._make_optimiser()

    def _load_initial_weights(self, init: str) -> None:
        """Both networks from ``init`` ("shipped" or a weights path): training further from trained weights."""
        from ..nn.weights import load_networks

        networks = load_networks(None if init == "shipped" else init, device=self.device)
        if not networks.trained:
            from ..errors import WeightsError

            raise WeightsError(f"--init {init}: no trained weights there ({networks.source})")
        self.spinnet.load_state_dict(networks.spinnet.state_dict())
        self.costnet.load_state_dict(networks.costnet.state_dict())
        self.log(f"initialised from {networks.source}")

    # ---- optimiser per stage ---------------------------------------------------
    def _make_optimiser(self) -> None:
        params = self.spinnet.parameters() if self.state.stage == "descriptor" else self.costnet.parameters()
        self.optimiser = torch.optim.Adam(params, lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimiser, step_size=self.cfg.lr_halve_every, gamma=0.5)

    @property
    def checkpoint_path(self) -> Path:
        return self.workdir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        payload = {
            "state": asdict(self.state),
            "spinnet": self.spinnet.state_dict(),
            "costnet": self.costnet.state_dict(),
            "optimiser": self.optimiser.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "config": asdict(self.cfg),
        }
        atomic_write(self.checkpoint_path, lambda handle: torch.save(payload, handle))

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.exists():
            return False
        payload = torch.load(self.checkpoint_path, map_location=self.device, weights_only=False)
        self.state = TrainState(**payload["state"])
        self.spinnet.load_state_dict(payload["spinnet"])
        self.costnet.load_state_dict(payload["costnet"])
        self._make_optimiser()
        self.optimiser.load_state_dict(payload["optimiser"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.rng.bit_generator.state = payload["rng"]
        torch.set_rng_state(payload["torch_rng"])
        return True

    # ---- one step of each stage ------------------------------------------------
    def _autocast(self):
        return bf16_autocast(self.device, self.cfg.bf16 and self.device.type == "cpu")

    def _descriptor_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        with self._autocast():
            desc_s, eqv_s = self.spinnet(batch["source"].float())
            desc_t, eqv_t = self.spinnet(batch["target"].float())
        safe = self.cfg.safe_radius_voxels * batch["voxel"]
        l_desc, acc = batch_hard_contrastive(desc_s, desc_t, batch["target_keypoints"], safe)
        l_eqv, yaw_acc = equivariance_cross_entropy(eqv_s, eqv_t, batch["yaw"])
        total = self.cfg.descriptor_weight * l_desc + l_eqv
        return {"loss": total, "desc": l_desc, "eqv": l_eqv, "match_acc": acc, "eqv_acc": yaw_acc}

    def _yaw_losses(self, batch: dict[str, torch.Tensor], extra_yaw: torch.Tensor | None) -> dict[str, torch.Tensor]:
        with torch.no_grad(), self._autocast():
            _, eqv_s = self.spinnet(batch["source"].float())
            _, eqv_t = self.spinnet(batch["target"].float())
        eqv_s, eqv_t = eqv_s.float(), eqv_t.float()
        yaw = batch["yaw"]
        if extra_yaw is not None:
            # the map is exactly SO(2)-equivariant, so rolling it by k bins = rotating the target patch by 18k deg
            eqv_t = torch.stack([torch.roll(m, int(k), dims=-1) for m, k in zip(eqv_t, extra_yaw)])
            yaw = torch.remainder(yaw + extra_yaw.to(yaw), float(NUM_AZIMUTH))
        with self._autocast():
            scores = self.costnet(eqv_s, eqv_t)
        loss, abs_err = yaw_huber(scores.float(), yaw)
        return {"loss": loss, "yaw_err_bins": abs_err.mean(), "yaw_within_1bin": (abs_err < 1.0).float().mean()}

    # ---- loop -----------------------------------------------------------------
    def validate(self) -> dict[str, float]:
        self.spinnet.eval(), self.costnet.eval()
        sums: dict[str, float] = {}
        batches = 0
        with torch.no_grad():
            for start in range(0, len(self.val_idx), self.cfg.batch_size):
                idx = self.val_idx[start : start + self.cfg.batch_size]
                if len(idx) < 4:
                    continue
                batch = _batch(self.data, idx, self.device)
                out = self._descriptor_losses(batch) if self.state.stage == "descriptor" else self._yaw_losses(batch, None)
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                batches += 1
        self.spinnet.train(self.state.stage == "descriptor"), self.costnet.train(self.state.stage == "yaw")
        return {f"val_{k}": v / max(batches, 1) for k, v in sums.items()}

    def run(self, resume: bool = True, progress: Callable[[str, int, int, dict], None] | None = None, max_minutes: float | None = None) -> TrainState:
        if resume and self.load_checkpoint():
            self.log(f"resumed at stage {self.state.stage}, step {self.state.step}")
        started = time.monotonic()
        last_ckpt = time.monotonic()
        for stage, steps in (("descriptor", self.cfg.steps_descriptor), ("yaw", self.cfg.steps_yaw)):
            if self.state.stage == "yaw" and stage == "descriptor":
                continue
            if self.state.stage != stage:
                self.state.stage, self.state.step = stage, 0
                self._make_optimiser()
            self.spinnet.train(stage == "descriptor")
            self.costnet.train(stage == "yaw")
            while self.state.step < steps:
                idx = self.rng.choice(self.train_idx, size=min(self.cfg.batch_size, len(self.train_idx)), replace=False)
                batch = _batch(self.data, idx, self.device)
                if stage == "descriptor":
                    out = self._descriptor_losses(batch)
                else:
                    extra = torch.from_numpy(self.rng.integers(0, NUM_AZIMUTH, len(idx)))
                    out = self._yaw_losses(batch, extra)
                self.optimiser.zero_grad(set_to_none=True)
                out["loss"].backward()
                self.optimiser.step()
                self.scheduler.step()
                self.state.step += 1
                figures = {k: float(v.detach()) for k, v in out.items()}
                if self.state.step % self.cfg.validate_every == 0 or self.state.step == steps:
                    figures.update(self.validate())
                    self.state.history.append({"stage": stage, "step": self.state.step, **figures})
                if progress is not None:
                    progress(stage, self.state.step, steps, figures)
                if time.monotonic() - last_ckpt > 60 * self.cfg.checkpoint_minutes:
                    self.save_checkpoint()
                    last_ckpt = time.monotonic()
                if max_minutes is not None and time.monotonic() - started > 60 * max_minutes:
                    self.save_checkpoint()
                    self.log(f"stopped after {max_minutes} min at stage {stage} step {self.state.step}; rerun to resume")
                    return self.state
            self.save_checkpoint()
        return self.state

    def export(self, path: Path, meta: dict | None = None) -> None:
        """Write the trained networks in the package's weights format."""
        info = {"trainer": asdict(self.cfg), "history": self.state.history[-10:], **(meta or {})}
        save_networks(path, self.spinnet.eval().cpu(), self.costnet.eval().cpu(), info)
