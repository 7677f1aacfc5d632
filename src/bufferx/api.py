"""The one call: ``bufferx.register(source, target)``, with one loaded pipeline per configuration."""
from __future__ import annotations

from typing import Any, Callable

from . import pipeline
from .config import BufferXConfig, resolve_config
from .result import RegistrationResult

__all__ = ["register"]


def register(
    source: Any,
    target: Any,
    *,
    preset: str = "default",
    config: BufferXConfig | None = None,
    seed: int = 0,
    weights: str | None = None,
    device: str = "auto",
    refine: str | None = None,
    scale: str | None = None,
    progress: Callable[[str], None] | None = None,
    init: Any = None,
) -> RegistrationResult:
    """One call: ``T_target_source`` between two clouds (arrays, tensors, open3d clouds or paths).

    ``config`` overrides ``preset``; ``weights`` and ``device`` override the config's network section;
    ``refine`` ("icp" or "none") overrides ``config.refine.method`` (ICP needs ``bufferx[open3d]``);
    ``scale`` ("fixed" or "estimate") overrides ``config.scale``: "estimate" returns the similarity
    ``[s R | t]`` with ``result.scale`` = s (clouds in different units or of unknown scale).
    ``progress``: called with each stage's name as it starts (``BufferX.register``). ``init``: a rough
    ``T_target_source`` (4, 4) or (3, 4): registered locally from it (no network), globally only when that is not
    judged a success; ``result.initial_pose`` says which (docs/ALGORITHM.md section 18).
    """
    cfg = resolve_config(preset, config, weights=weights, device=device, refine=refine)
    if scale is not None:
        cfg = cfg.replace(scale=scale)
    return _cached_pipeline(cfg).register(source, target, seed=seed, progress=progress, init=init)


_PIPELINES: dict[str, "pipeline.BufferX"] = {}


def _cached_pipeline(cfg: BufferXConfig) -> "pipeline.BufferX":
    """Reuse one loaded model per configuration across calls of ``register``."""
    key = cfg.to_json()
    if key not in _PIPELINES:
        if len(_PIPELINES) > 4:
            _PIPELINES.clear()
        _PIPELINES[key] = pipeline.BufferX(cfg)
    return _PIPELINES[key]
