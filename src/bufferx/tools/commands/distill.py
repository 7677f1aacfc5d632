"""``bufferx distill``: build the simulated cache (if missing), distil CompactSpinNet from the shipped
Mini-SpinNet (training/distill.py), export its weights; resumable."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def distill_command(
    workdir: Path = typer.Option(Path("runs/compact"), "--workdir", help="cache, teacher targets, checkpoints and logs"),
    out: Path = typer.Option(Path("runs/compact/compact.pt"), "--out", help="where to write the CompactSpinNet weights"),
    pairs: int = typer.Option(500, "--pairs", help="simulated pairs to cut samples from (seed --seed)"),
    workers: int = typer.Option(2, "--workers", help="processes that simulate pairs"),
    steps: int = typer.Option(6000, "--steps", help="training steps"),
    batch_size: int = typer.Option(64, "--batch-size", help="patch pairs per step"),
    lr_halve_every: int = typer.Option(2000, "--lr-halve-every", help="steps between learning-rate halvings"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="stop (with a checkpoint) after this long"),
    threads: int = typer.Option(1, "--threads", help="torch threads of the training"),
    seed: int = typer.Option(0, "--seed", help="random seed of the simulation and the training"),
) -> None:
    """Distil CompactSpinNet from the shipped Mini-SpinNet on simulated scans and write its weights."""
    from rich.console import Console

    from ...io import atomic_write
    from ...training.cache import build_synthetic_cache
    from ...training.distill import DistillConfig, Distiller

    console = Console(stderr=True)
    shards = build_synthetic_cache(workdir / "cache", seed, pairs, workers, log=console.print)
    if not shards:
        from ...errors import BufferXError

        raise BufferXError(f"no training samples from {pairs} simulated pairs")
    cfg = DistillConfig(steps=steps, batch_size=batch_size, lr_halve_every=lr_halve_every, num_threads=threads,
                        seed=seed)
    distiller = Distiller(shards, workdir, cfg, log=console.print)
    console.print(f"{len(distiller.train_idx)} train / {len(distiller.val_idx)} validation samples")
    console.print(json.dumps(distiller.teacher_validation()), highlight=False)
    keys = ("loss", "match_acc", "eqv_acc", "val_loss", "val_match_acc", "val_eqv_acc")

    def report(step: int, figures: dict) -> None:
        if "val_loss" in figures:
            console.print(step, " ".join(f"{k} {figures[k]:.3f}" for k in keys if k in figures), highlight=False)

    state = distiller.run(resume=True, max_minutes=max_minutes, progress=report)
    atomic_write(workdir / "history.json", json.dumps(state.history, indent=1))
    distiller.export(out, {"data": "synthetic", "pairs": pairs, "seed": seed})
    done = "finished" if state.step >= cfg.steps else "not finished (rerun to resume)"
    console.print(f"{done}: step {state.step}, {state.seconds:.0f} s of training; wrote {out}", highlight=False)
