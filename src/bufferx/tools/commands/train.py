"""``bufferx train``: simulate pairs, cache binned patches, train both stages, export weights."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..options import DeviceOption


def _parse_kinds(text: str | None) -> tuple[str, ...] | None:
    """"object,cad,rgbd" -> ("object", "cad", "rgbd"); unknown names are an error naming the known ones."""
    if not text:
        return None
    from ...errors import ConfigError
    from ...synth.pairs import SET_KINDS

    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    unknown = [k for k in kinds if k not in SET_KINDS]
    if unknown or not kinds:
        raise ConfigError(f"--kinds: unknown kind(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(SET_KINDS)}")
    return kinds


def train_command(
    out: Path = typer.Option(Path("weights.pt"), "--out", help="where to write the trained weights"),
    data: str = typer.Option(
        "synthetic", "--data",
        help="synthetic (default, simulated scans only); NAME:ROOT for a dataset in a public layout "
             "(3dmatch:/data/3DMatch, kitti:/data/kitti, pairs:pairs.csv, any `bufferx benchmark` loader); "
             "or a folder of cached shards"),
    workdir: Path = typer.Option(Path("runs/train"), "--workdir", help="cache, checkpoints and logs"),
    pairs: int = typer.Option(400, "--pairs", help="simulated pairs to cut samples from"),
    steps_descriptor: int = typer.Option(4000, "--steps-descriptor", help="training steps of Mini-SpinNet (stage 1)"),
    steps_yaw: int = typer.Option(1500, "--steps-yaw", help="training steps of CostNet, the yaw head (stage 2)"),
    batch_size: int = typer.Option(64, "--batch-size", help="patch pairs per step"),
    lr_halve_every: int = typer.Option(2500, "--lr-halve-every", help="steps between learning-rate halvings"),
    workers: int = typer.Option(2, "--workers", help="processes that simulate pairs"),
    seed: int = typer.Option(0, "--seed", help="random seed of the simulation and the training"),
    device: DeviceOption = "auto",
    bf16: bool = typer.Option(False, "--bf16/--no-bf16", help="bfloat16 autocast on CPU"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="stop (with a checkpoint) after this long"),
    resume: bool = typer.Option(True, "--resume/--restart", help="continue from the checkpoint in --workdir"),
    init: Optional[str] = typer.Option(
        None, "--init", help="start from trained weights instead of a random initialisation: 'shipped' (the "
                             "package's) or a weights file; a checkpoint in --workdir still wins"),
    lr: float = typer.Option(1e-3, "--lr", help="Adam learning rate at step 0 (lower to train further from --init)"),
    kinds: Optional[str] = typer.Option(
        None, "--kinds", help="simulated kinds to cycle, comma-separated, repeats allowed (object,cad,low_overlap,...: "
                              "object and cad twice as often); default every kind once"),
) -> None:
    """Train Mini-SpinNet and CostNet on simulated scans (no real data) and write weights."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from ...training.cache import build_dataset_cache, build_synthetic_cache
    from ...training.trainer import TrainConfig, Trainer

    console = Console(stderr=True)
    workdir.mkdir(parents=True, exist_ok=True)
    kind_cycle = _parse_kinds(kinds)
    if data == "synthetic":
        shards = build_synthetic_cache(workdir / "cache", seed, pairs, workers, log=console.print, kinds=kind_cycle)
    elif ":" in data and not Path(data).exists():
        name, root = data.split(":", 1)
        shards = build_dataset_cache(workdir / "cache", name, root, seed, log=console.print)
    else:
        shards = sorted(Path(data).glob("**/shard_*.pt"))
    if not shards:
        from ...errors import BufferXError

        raise BufferXError(f"no training shards found for --data {data}")
    config = TrainConfig(steps_descriptor=steps_descriptor, steps_yaw=steps_yaw, batch_size=batch_size, lr_halve_every=lr_halve_every,
                         device=device, bf16=bf16, seed=seed, lr=lr, init_weights=init)
    trainer = Trainer(shards, workdir, config, log=console.print)
    console.print(f"training on {len(trainer.train_idx)} samples (validation {len(trainer.val_idx)}) on {trainer.device}")
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("{task.fields[figures]}"), TimeElapsedColumn(), console=console) as bar:
        tasks = {
            "descriptor": bar.add_task("descriptor", total=steps_descriptor, figures=""),
            "yaw": bar.add_task("yaw", total=steps_yaw, figures=""),
        }

        def report(stage: str, step: int, total: int, figures: dict) -> None:
            keys = ("loss", "match_acc", "eqv_acc", "yaw_within_1bin", "val_match_acc", "val_yaw_within_1bin")
            text = " ".join(f"{k} {figures[k]:.3f}" for k in keys if k in figures)
            bar.update(tasks[stage], completed=step, figures=text)

        state = trainer.run(resume=resume, progress=report, max_minutes=max_minutes)
    from ...io import atomic_write

    atomic_write(workdir / "history.json", json.dumps(state.history, indent=1))
    finished = state.stage == "yaw" and state.step >= steps_yaw
    if finished:
        trainer.export(out, {"data": data, "pairs": pairs, "seed": seed, "samples": len(trainer.train_idx),
                             "kinds": list(kind_cycle) if kind_cycle else None, "init": init})
        console.print(f"wrote {out}")
    else:
        console.print(f"not finished (stage {state.stage}, step {state.step}); rerun the same command to resume")
