"""Distillation of CompactSpinNet (nn/compact.py) from the shipped Mini-SpinNet, on simulated patches.

Data: the binned-patch shards of training/data.py (``bufferx train``'s cache, float16). The teacher
(Mini-SpinNet, frozen, its inference copy) is run once over every cached patch; its descriptors,
equivariant maps and point-layer outputs are stored beside the cache (``teacher.pt``, float16) and
reused. The student's point layer is the teacher's, copied and frozen (it is 3 % of the student's
multiply-adds but was half of a training step's time), so the student trains from the cached
(420, 16) point features.

Loss per step (B positive pairs, both sides through the student):

- ``descriptor_weight`` x batch-hard contrastive + equivariance cross-entropy (training/losses.py, as
  stage 1 of the full network);
- ``distill_descriptor`` x squared distance to the teacher's unit descriptor;
- ``distill_map`` x (1 - cosine) to the teacher's equivariant map, averaged over the 140 cells;
- ``distill_scores`` x KL divergence from the teacher's circular-correlation distribution over the 20
  yaw bins (temperature 10, as the cross-entropy) to the student's.

Adam, learning rate halved on a fixed schedule, a checkpoint every few minutes (resumable),
``max_minutes`` to stop cleanly. The command is ``bufferx distill`` (tools/commands/distill.py).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..io import atomic_write
from ..nn.compact import CompactConfig, CompactSpinNet
from ..nn.yaw import correlation_scores
from .data import PatchPairDataset
from .losses import batch_hard_contrastive, equivariance_cross_entropy


@dataclass(frozen=True)
class DistillConfig:
    steps: int = 6000
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-6
    lr_halve_every: int = 2000
    checkpoint_minutes: float = 3.0
    validate_every: int = 250
    val_fraction: float = 0.05
    safe_radius_voxels: float = 4.0
    descriptor_weight: float = 4.0
    distill_descriptor: float = 2.0
    distill_map: float = 2.0
    distill_scores: float = 1.0
    temperature: float = 10.0
    seed: int = 0
    num_threads: int | None = 1
    network: dict = field(default_factory=lambda: asdict(CompactConfig(blocks=6)))


@dataclass
class DistillState:
    step: int = 0
    seconds: float = 0.0
    history: list = field(default_factory=list)


def teacher_targets(data: dict[str, torch.Tensor], path: Path, weights: str | None = None, chunk: int = 256,
                    log: Callable[[str], None] = print) -> dict[str, torch.Tensor]:
    """Teacher (Mini-SpinNet, float32 inference copy) descriptors / maps of every cached patch, float16,
    cached at ``path`` (rebuilt when the sample count differs)."""
    n = len(data["yaw"])
    if path.exists():
        cached = torch.load(path, weights_only=True)
        if len(cached["desc_source"]) == n:
            if "feat_source" not in cached:  # a cache from before the frozen point layer
                cached.update(point_features(data, weights, chunk))
                atomic_write(path, lambda handle: torch.save(cached, handle))
            return cached
    from ..nn.inference import InferenceSpinNet
    from ..nn.weights import load_networks

    teacher = InferenceSpinNet(load_networks(weights, device="cpu").spinnet, torch.float32)
    out: dict[str, torch.Tensor] = {}
    started = time.monotonic()
    with torch.inference_mode():
        for side in ("source", "target"):
            descs, maps = [], []
            for start in range(0, n, chunk):
                d, m = teacher(data[side][start : start + chunk].float())
                descs.append(d.half()), maps.append(m.half())
            out[f"desc_{side}"], out[f"map_{side}"] = torch.cat(descs), torch.cat(maps)
    out.update(point_features(data, weights, chunk))
    atomic_write(path, lambda handle: torch.save(out, handle))
    log(f"teacher targets of {2 * n} patches in {time.monotonic() - started:.0f} s -> {path}")
    return out


def point_features(data: dict[str, torch.Tensor], weights: str | None = None, chunk: int = 512) -> dict[str, torch.Tensor]:
    """Mini-SpinNet's point layer (BN folded) on every cached patch: feat_source / feat_target (N, 420, 16) float16."""
    from ..nn.inference import InferenceSpinNet
    from ..nn.weights import load_networks

    teacher = InferenceSpinNet(load_networks(weights, device="cpu").spinnet, torch.float32)
    w, b = teacher.point_layer()
    out = {}
    with torch.inference_mode():
        for side in ("source", "target"):
            parts = []
            for start in range(0, len(data[side]), chunk):
                cells = data[side][start : start + chunk].float()
                parts.append(torch.relu((cells.permute(0, 2, 3, 1) @ w.t()).amax(dim=2) + b).half())
            out[f"feat_{side}"] = torch.cat(parts)
    return out


def copy_point_layer(net: CompactSpinNet, weights: str | None = None) -> None:
    """Mini-SpinNet's point layer into ``net`` (weights and BN statistics), frozen."""
    from ..nn.weights import load_networks

    net.pnt_layer.load_state_dict(load_networks(weights, device="cpu").spinnet.pnt_layer.state_dict())
    for p in net.pnt_layer.parameters():
        p.requires_grad_(False)


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(n * val_fraction)))
    return order[n_val:], order[:n_val]


class Distiller:
    def __init__(self, shards: list[Path], workdir: Path, config: DistillConfig = DistillConfig(),
                 teacher_weights: str | None = None, log: Callable[[str], None] = print):
        self.cfg, self.workdir, self.log = config, Path(workdir), log
        self.workdir.mkdir(parents=True, exist_ok=True)
        if config.num_threads:
            torch.set_num_threads(config.num_threads)
        torch.manual_seed(config.seed)
        self.data = PatchPairDataset(shards).data
        self.data.update(teacher_targets(self.data, self.workdir / "teacher.pt", teacher_weights, log=log))
        del self.data["source"], self.data["target"]  # the student trains from the cached point features
        self.train_idx, self.val_idx = _split(len(self.data["yaw"]), config.val_fraction, config.seed)
        self.net = CompactSpinNet(CompactConfig(**config.network))
        copy_point_layer(self.net, teacher_weights)
        self.state = DistillState()
        self.rng = np.random.default_rng(config.seed)
        trainable = [p for p in self.net.parameters() if p.requires_grad]
        self.optimiser = torch.optim.Adam(trainable, lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimiser, step_size=config.lr_halve_every, gamma=0.5)

    @property
    def checkpoint_path(self) -> Path:
        return self.workdir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        payload = {"state": asdict(self.state), "net": self.net.state_dict(), "optimiser": self.optimiser.state_dict(),
                   "scheduler": self.scheduler.state_dict(), "rng": self.rng.bit_generator.state,
                   "torch_rng": torch.get_rng_state(), "config": asdict(self.cfg)}
        atomic_write(self.checkpoint_path, lambda handle: torch.save(payload, handle))

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.exists():
            return False
        payload = torch.load(self.checkpoint_path, map_location="cpu", weights_only=False)
        self.state = DistillState(**payload["state"])
        self.net.load_state_dict(payload["net"])
        self.optimiser.load_state_dict(payload["optimiser"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.rng.bit_generator.state = payload["rng"]
        torch.set_rng_state(payload["torch_rng"])
        return True

    def _batch(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        idx = torch.from_numpy(index)
        return {k: v[idx] for k, v in self.data.items()}

    def losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        n = len(batch["yaw"])
        desc, eqv = self.net.from_point_features(torch.cat([batch["feat_source"], batch["feat_target"]]).float())
        desc_s, desc_t, eqv_s, eqv_t = desc[:n], desc[n:], eqv[:n], eqv[n:]
        l_con, acc = batch_hard_contrastive(desc_s, desc_t, batch["target_keypoints"], cfg.safe_radius_voxels * batch["voxel"])
        l_eqv, yaw_acc = equivariance_cross_entropy(eqv_s, eqv_t, batch["yaw"])
        t_desc = torch.cat([batch["desc_source"], batch["desc_target"]]).float()
        t_map = torch.cat([batch["map_source"], batch["map_target"]]).float()
        l_kd_desc = (desc - t_desc).pow(2).sum(dim=1).mean()
        l_kd_map = (1.0 - (eqv * t_map).sum(dim=1)).mean()
        t_scores = correlation_scores(batch["map_source"].float(), batch["map_target"].float()) / cfg.temperature
        s_scores = correlation_scores(eqv_s, eqv_t) / cfg.temperature
        l_kd_scores = F.kl_div(F.log_softmax(s_scores, dim=1), F.log_softmax(t_scores, dim=1), log_target=True,
                               reduction="batchmean")
        total = (cfg.descriptor_weight * l_con + l_eqv + cfg.distill_descriptor * l_kd_desc
                 + cfg.distill_map * l_kd_map + cfg.distill_scores * l_kd_scores)
        return {"loss": total, "desc": l_con, "eqv": l_eqv, "kd_desc": l_kd_desc, "kd_map": l_kd_map,
                "kd_scores": l_kd_scores, "match_acc": acc, "eqv_acc": yaw_acc}

    def validate(self) -> dict[str, float]:
        self.net.eval()
        sums: dict[str, float] = {}
        batches = 0
        with torch.no_grad():
            for start in range(0, len(self.val_idx), self.cfg.batch_size):
                idx = self.val_idx[start : start + self.cfg.batch_size]
                if len(idx) < self.cfg.batch_size:
                    continue  # in-batch accuracy depends on the batch size: full batches only
                for k, v in self.losses(self._batch(idx)).items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                batches += 1
        self.net.train()
        return {f"val_{k}": v / max(batches, 1) for k, v in sums.items()}

    def teacher_validation(self) -> dict[str, float]:
        """The teacher's in-batch match accuracy and correlation-argmax yaw accuracy on the same batches."""
        sums, batches = {"match_acc": 0.0, "eqv_acc": 0.0}, 0
        for start in range(0, len(self.val_idx), self.cfg.batch_size):
            idx = self.val_idx[start : start + self.cfg.batch_size]
            if len(idx) < self.cfg.batch_size:
                continue
            b = self._batch(idx)
            _, acc = batch_hard_contrastive(b["desc_source"].float(), b["desc_target"].float(), b["target_keypoints"],
                                            self.cfg.safe_radius_voxels * b["voxel"])
            _, yaw_acc = equivariance_cross_entropy(b["map_source"].float(), b["map_target"].float(), b["yaw"])
            sums["match_acc"] += float(acc)
            sums["eqv_acc"] += float(yaw_acc)
            batches += 1
        return {f"teacher_val_{k}": v / max(batches, 1) for k, v in sums.items()}

    def run(self, resume: bool = True, max_minutes: float | None = None,
            progress: Callable[[int, dict], None] | None = None) -> DistillState:
        if resume and self.load_checkpoint():
            self.log(f"resumed at step {self.state.step}")
        started = last_ckpt = time.monotonic()
        seconds_before = self.state.seconds
        self.net.train()
        while self.state.step < self.cfg.steps:
            idx = self.rng.choice(self.train_idx, size=min(self.cfg.batch_size, len(self.train_idx)), replace=False)
            out = self.losses(self._batch(idx))
            self.optimiser.zero_grad(set_to_none=True)
            out["loss"].backward()
            self.optimiser.step()
            self.scheduler.step()
            self.state.step += 1
            self.state.seconds = seconds_before + time.monotonic() - started
            figures = {k: float(v.detach()) for k, v in out.items()}
            if self.state.step % self.cfg.validate_every == 0 or self.state.step == self.cfg.steps:
                figures.update(self.validate())
                figures["seconds"] = round(self.state.seconds, 1)
                self.state.history.append({"step": self.state.step, **figures})
            if progress is not None:
                progress(self.state.step, figures)
            if time.monotonic() - last_ckpt > 60 * self.cfg.checkpoint_minutes:
                self.save_checkpoint()
                last_ckpt = time.monotonic()
            if max_minutes is not None and time.monotonic() - started > 60 * max_minutes:
                break
        self.save_checkpoint()
        return self.state

    def export(self, path: Path, meta: dict | None = None) -> Path:
        from ..nn.weights import save_compact

        info = {"distill": {k: v for k, v in asdict(self.cfg).items()}, "steps_done": self.state.step,
                "train_seconds": round(self.state.seconds), "samples": int(len(self.train_idx)),
                "history": self.state.history[-6:], **(meta or {})}
        return save_compact(path, self.net.eval(), info)
