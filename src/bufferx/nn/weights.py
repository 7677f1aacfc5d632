"""Network weights: our own checkpoint format, the reference layout, device choice.

Own format (``save_networks``)::

    {"format": "bufferx-weights", "version": 1,
     "spinnet": MiniSpinNet state dict, "costnet": CostNet state dict, "meta": {...}}

Reference layout (the public BUFFER-X checkpoints): one flat state dict, possibly
nested under "state_dict" / "model" / "net" and prefixed "module.", with keys
``Desc.pnt_layer.*``, ``Desc.conv_net.ops.{i}.*``, ``Desc.pool_layer.*`` and
``Pose.conv.ops.{i}.*``. The reference trains in two stages and writes
``<run>/Desc/best.pth`` and ``<run>/Pose/best.pth``; pass the ``<run>`` folder to take
``Desc.*`` from the first and ``Pose.*`` from the second.
"""
from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError, WeightsError

if TYPE_CHECKING:  # torch and the networks are imported by the functions that use them
    import torch
    from torch import nn

    from .costnet import CostNet
    from .spinnet import MiniSpinNet

FORMAT_NAME = "bufferx-weights"
FORMAT_VERSION = 1
RANDOM_INIT_SEED = 0
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "bufferx.pt"
SHIPPED_COMPACT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "compact.pt"
COMPACT_FORMAT_NAME = "bufferx-compact-weights"

# reference key prefix -> (network, our prefix)
_REFERENCE_PREFIXES = {
    "Desc.pnt_layer.": ("spinnet", "pnt_layer."),
    "Desc.conv_net.ops.": ("spinnet", "conv_net."),
    "Desc.pool_layer.": ("spinnet", "pool_layer."),
    "Pose.conv.ops.": ("costnet", "conv."),
}
_CONTAINER_KEYS = ("state_dict", "model", "net")
_REFERENCE_STAGE_FILES = {"Desc": Path("Desc") / "best.pth", "Pose": Path("Pose") / "best.pth"}
_SHOWN_KEYS = 5


@dataclass(frozen=True)
class Networks:
    """Both networks in eval mode on ``device``; ``source`` says where the weights came from."""

    spinnet: MiniSpinNet
    costnet: CostNet
    device: torch.device
    source: str
    trained: bool
    meta: dict[str, Any] = field(default_factory=dict)


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """"auto" (CUDA when available, else CPU), "cpu", "cuda", "cuda:N" -> torch.device.

    Raises ConfigError for an unknown name or a CUDA device this machine does not have.
    """
    import torch

    if isinstance(device, torch.device):
        device = str(device)
    name = str(device).strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"device {device!r} is not a device name; use 'auto', 'cpu', 'cuda' or 'cuda:N'") from exc
    if resolved.type == "cpu":
        return torch.device("cpu")
    if resolved.type != "cuda":
        raise ConfigError(f"device {device!r} is not supported; use 'auto', 'cpu', 'cuda' or 'cuda:N'")
    if not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} asks for CUDA, but torch sees no CUDA device here; use 'cpu' or 'auto'")
    if resolved.index is not None and resolved.index >= torch.cuda.device_count():
        raise ConfigError(f"device {device!r} does not exist: torch sees {torch.cuda.device_count()} CUDA device(s)")
    return resolved


def build_networks(seed: int = RANDOM_INIT_SEED) -> tuple[MiniSpinNet, CostNet]:
    """Freshly initialised (MiniSpinNet, CostNet), the same for the same seed; global RNG untouched."""
    import torch

    from .costnet import CostNet
    from .spinnet import MiniSpinNet

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MiniSpinNet(), CostNet()


# ---------------------------------------------------------------- reference layout

def _strip_module_prefix(state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Drop DataParallel's leading "module." (repeatedly) from every key."""
    out = {}
    for key, value in state_dict.items():
        while key.startswith("module."):
            key = key[len("module."):]
        out[key] = value
    return out


def _unwrap_container(obj: Any) -> Any:
    """A checkpoint dict holding {"state_dict"|"model"|"net": state dict} -> that state dict."""
    while isinstance(obj, Mapping):
        inner = next((obj[k] for k in _CONTAINER_KEYS if isinstance(obj.get(k), Mapping)), None)
        if inner is None:
            return obj
        obj = inner
    return obj


def _is_reference_layout(state_dict: Mapping[str, Any]) -> bool:
    return any(str(k).startswith(("Desc.", "Pose.")) for k in state_dict)


def map_reference_state_dict(state_dict: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Reference-layout state dict -> (MiniSpinNet state dict, CostNet state dict).

    Accepts the "module." prefix. Keys outside ``Desc.*`` / ``Pose.*`` raise
    WeightsError; so do ``Desc.*`` / ``Pose.*`` keys that are not network layers.
    Completeness and shapes are checked when loading (``check_state_dict``).
    """
    spinnet_sd: dict[str, torch.Tensor] = {}
    costnet_sd: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in _strip_module_prefix(state_dict).items():
        for ref_prefix, (network, our_prefix) in _REFERENCE_PREFIXES.items():
            if key.startswith(ref_prefix):
                target = spinnet_sd if network == "spinnet" else costnet_sd
                target[our_prefix + key[len(ref_prefix):]] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise WeightsError(f"reference state dict has {len(unknown)} key(s) outside the BUFFER-X networks: {_few(unknown)}")
    return spinnet_sd, costnet_sd


def to_reference_state_dict(spinnet: MiniSpinNet, costnet: CostNet) -> dict[str, torch.Tensor]:
    """Our two networks -> one state dict in the reference layout (inverse of ``map_reference_state_dict``)."""
    out: dict[str, torch.Tensor] = {}
    for network, module in (("spinnet", spinnet), ("costnet", costnet)):
        for key, value in module.state_dict().items():
            ref_prefix = next(
                rp for rp, (net, our) in _REFERENCE_PREFIXES.items() if net == network and key.startswith(our)
            )
            _, our_prefix = _REFERENCE_PREFIXES[ref_prefix]
            out[ref_prefix + key[len(our_prefix):]] = value.detach().cpu().clone()
    return out


# ---------------------------------------------------------------- checking and loading

def _few(keys: list[str]) -> str:
    shown = ", ".join(keys[:_SHOWN_KEYS])
    return shown + (f", ... ({len(keys) - _SHOWN_KEYS} more)" if len(keys) > _SHOWN_KEYS else "")


def check_state_dict(name: str, state_dict: Mapping[str, Any], module: nn.Module, source: str) -> dict[str, torch.Tensor]:
    """Validate ``state_dict`` against ``module``: same keys, tensors, same shapes.

    A missing BatchNorm ``num_batches_tracked`` counter is filled from the module (it
    does not affect inference; old checkpoints lack it). Anything else raises
    WeightsError naming ``source``, the network and a few offending keys.
    """
    import torch

    expected = module.state_dict()
    given = dict(state_dict)
    for key in expected:
        if key.endswith("num_batches_tracked") and key not in given:
            given[key] = expected[key].clone()
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    not_tensor = [k for k in given if k in expected and not isinstance(given[k], torch.Tensor)]
    wrong_shape = [
        f"{k} {tuple(given[k].shape)} != {tuple(expected[k].shape)}"
        for k in expected
        if k in given and isinstance(given[k], torch.Tensor) and given[k].shape != expected[k].shape
    ]
    problems = []
    if missing:
        problems.append(f"missing {_few(missing)}")
    if unexpected:
        problems.append(f"unexpected {_few(unexpected)}")
    if not_tensor:
        problems.append(f"not tensors {_few(not_tensor)}")
    if wrong_shape:
        problems.append(f"wrong shapes {_few(wrong_shape)}")
    if problems:
        raise WeightsError(f"weights {source} do not fit {name}: " + "; ".join(problems))
    return given


def _read_checkpoint(path: Path, trust_pickle: bool) -> Any:
    """torch.load a file on CPU, tensors-only unless ``trust_pickle``; WeightsError naming the path."""
    import torch

    if not path.exists():
        raise WeightsError(f"weights file '{path}' does not exist")
    if not path.is_file():
        raise WeightsError(f"weights path '{path}' is not a file")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as exc:  # torch raises many types for corrupt / foreign files
        raise WeightsError(f"cannot read weights file '{path}': {_describe_load_error(exc)}") from exc


def _describe_load_error(exc: Exception) -> str:
    """One line out of torch.load's long messages: foreign objects vs a corrupt / non-torch file."""
    text = str(exc)
    unsupported = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if unsupported:
        return (f"it stores Python objects besides tensors ({unsupported.group(1)}); "
                "if you trust the file, load it with trust_pickle=True")
    detail = re.search(r"WeightsUnpickler error:\s*(.+)", text)
    if detail:
        return f"not a PyTorch checkpoint, or corrupt ({detail.group(1).strip()})"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return f"not a PyTorch checkpoint, or corrupt ({lines[0] if lines else type(exc).__name__})"


def _split_checkpoint(obj: Any, source: str) -> tuple[Mapping, Mapping, dict]:
    """Loaded checkpoint object -> (spinnet state dict, costnet state dict, meta)."""
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT_NAME:
        if obj.get("version") != FORMAT_VERSION:
            raise WeightsError(f"weights {source} have {FORMAT_NAME} version {obj.get('version')!r}; this bufferx reads version {FORMAT_VERSION}")
        if not isinstance(obj.get("spinnet"), Mapping) or not isinstance(obj.get("costnet"), Mapping):
            raise WeightsError(f"weights {source} lack the 'spinnet' / 'costnet' state dicts")
        return obj["spinnet"], obj["costnet"], dict(obj.get("meta") or {})
    state_dict = _unwrap_container(obj)
    if isinstance(state_dict, Mapping):
        state_dict = _strip_module_prefix(state_dict)
        if _is_reference_layout(state_dict):
            spinnet_sd, costnet_sd = map_reference_state_dict(state_dict)
            return spinnet_sd, costnet_sd, {"layout": "reference"}
        shown = _few([str(k) for k in list(state_dict)[:_SHOWN_KEYS + 1]])
        raise WeightsError(f"weights {source} are neither a {FORMAT_NAME} file nor a reference BUFFER-X state dict (keys: {shown})")
    raise WeightsError(f"weights {source} hold a {type(obj).__name__}, not a state dict")


def _read_reference_run(folder: Path, trust_pickle: bool) -> tuple[Mapping, Mapping, dict]:
    """Reference run folder -> Desc.* of Desc/best.pth and Pose.* of Pose/best.pth."""
    parts = {}
    for stage, relative in _REFERENCE_STAGE_FILES.items():
        state_dict = _strip_module_prefix(_unwrap_container(_read_checkpoint(folder / relative, trust_pickle)))
        parts.update({k: v for k, v in state_dict.items() if k.startswith(stage + ".")})
    spinnet_sd, costnet_sd = map_reference_state_dict(parts)
    return spinnet_sd, costnet_sd, {"layout": "reference-run"}


def _is_reference_run(path: Path) -> bool:
    return path.is_dir() and all((path / rel).is_file() for rel in _REFERENCE_STAGE_FILES.values())


def load_networks(path: str | Path | None = None, device: str | torch.device = "auto", *, trust_pickle: bool = False) -> Networks:
    """Load both networks (eval mode, on ``device``) from our format or the reference layout.

    ``path`` None: the shipped ``bufferx/weights/bufferx.pt``; if the package has none,
    randomly initialised networks (seed ``RANDOM_INIT_SEED``) with ``trained=False``.
    A folder holding ``Desc/best.pth`` and ``Pose/best.pth`` is read as a reference run.
    Files are read tensors-only (``torch.load(weights_only=True)``) unless
    ``trust_pickle``. Raises WeightsError for a missing, unreadable or ill-fitting file
    and ConfigError for an unavailable device.
    """
    target_device = resolve_device(device)
    spinnet, costnet = build_networks(RANDOM_INIT_SEED)
    if path is None and not SHIPPED_WEIGHTS.is_file():
        source, trained, meta = f"random initialisation (seed {RANDOM_INIT_SEED}; no shipped weights at {SHIPPED_WEIGHTS})", False, {}
    else:
        weights_path = Path(path).expanduser() if path is not None else SHIPPED_WEIGHTS
        source = f"'{weights_path}'"
        if _is_reference_run(weights_path):
            spinnet_sd, costnet_sd, meta = _read_reference_run(weights_path, trust_pickle)
        else:
            spinnet_sd, costnet_sd, meta = _split_checkpoint(_read_checkpoint(weights_path, trust_pickle), source)
        spinnet.load_state_dict(check_state_dict("MiniSpinNet", spinnet_sd, spinnet, source))
        costnet.load_state_dict(check_state_dict("CostNet", costnet_sd, costnet, source))
        source, trained = str(weights_path), True
    return Networks(
        spinnet=spinnet.to(target_device).eval(),
        costnet=costnet.to(target_device).eval(),
        device=target_device,
        source=source,
        trained=trained,
        meta=meta,
    )


def save_networks(path: str | Path, spinnet: MiniSpinNet, costnet: CostNet, meta: Mapping[str, Any] | None = None) -> Path:
    """Write both networks in our format, atomically (temp file + os.replace); returns the path.

    ``meta`` must be JSON-serialisable (it is stored as plain Python values so the
    file stays loadable with ``weights_only=True``).
    """
    return _write_weights(path, meta, {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "spinnet": _cpu_state(spinnet),
        "costnet": _cpu_state(costnet),
    })


def _cpu_state(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}


def _write_weights(path: str | Path, meta: Mapping[str, Any] | None, payload: dict[str, Any]) -> Path:
    """``payload`` plus ``meta`` (checked JSON-serialisable, stored as plain values so the file loads with
    ``weights_only=True``) written atomically to ``path``; returns the path."""
    path = Path(path).expanduser()
    try:
        meta_plain = json.loads(json.dumps(dict(meta or {})))
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"weights meta for '{path}' must be JSON-serialisable: {exc}") from exc
    from ..errors import InputFileError
    from ..io import atomic_write
    import torch

    try:
        atomic_write(path, lambda handle: torch.save({**payload, "meta": meta_plain}, handle))
    except InputFileError as exc:
        raise WeightsError(f"cannot write weights file '{path}': {exc}") from exc
    return path


# ---------------------------------------------------------------- the compact network (nn/compact.py)

@dataclass(frozen=True)
class CompactNetwork:
    """CompactSpinNet in eval mode on ``device``; ``source`` says where the weights came from."""

    net: nn.Module
    device: torch.device
    source: str
    trained: bool
    meta: dict[str, Any] = field(default_factory=dict)


def load_compact(path: str | Path | None = None, device: str | torch.device = "auto") -> CompactNetwork:
    """Load CompactSpinNet from a ``bufferx-compact-weights`` file (tensors-only ``torch.load``).

    ``path`` None: the shipped ``bufferx/weights/compact.pt``; if the package has none, a randomly
    initialised network (seed ``RANDOM_INIT_SEED``) with ``trained=False``. The file records the
    network's widths (``config``), so other widths load too. Raises WeightsError for a missing,
    unreadable or ill-fitting file.
    """
    from .compact import CompactConfig, CompactSpinNet
    import torch

    target_device = resolve_device(device)
    if path is None and not SHIPPED_COMPACT_WEIGHTS.is_file():
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(RANDOM_INIT_SEED)
            net = CompactSpinNet()
        return CompactNetwork(net.to(target_device).eval(), target_device,
                              f"random initialisation (seed {RANDOM_INIT_SEED}; no shipped weights at {SHIPPED_COMPACT_WEIGHTS})",
                              False)
    weights_path = Path(path).expanduser() if path is not None else SHIPPED_COMPACT_WEIGHTS
    source = f"'{weights_path}'"
    obj = _read_checkpoint(weights_path, trust_pickle=False)
    if not (isinstance(obj, Mapping) and obj.get("format") == COMPACT_FORMAT_NAME):
        raise WeightsError(f"weights {source} are not a {COMPACT_FORMAT_NAME} file (network.architecture='compact' "
                           "reads the compact network's own weights; Mini-SpinNet / reference checkpoints go to "
                           "network.weights with architecture 'spinnet')")
    if obj.get("version") != FORMAT_VERSION:
        raise WeightsError(f"weights {source} have {COMPACT_FORMAT_NAME} version {obj.get('version')!r}; this bufferx reads version {FORMAT_VERSION}")
    try:
        config = CompactConfig(**dict(obj.get("config") or {}))
    except TypeError as exc:
        raise WeightsError(f"weights {source} have an unknown compact network config: {exc}") from exc
    net = CompactSpinNet(config)
    net.load_state_dict(check_state_dict("CompactSpinNet", obj.get("state_dict") or {}, net, source))
    return CompactNetwork(net.to(target_device).eval(), target_device, str(weights_path), True, dict(obj.get("meta") or {}))


def save_compact(path: str | Path, net: nn.Module, meta: Mapping[str, Any] | None = None) -> Path:
    """Write CompactSpinNet (state dict, widths, JSON-able meta) atomically; loadable tensors-only."""
    from dataclasses import asdict

    return _write_weights(path, meta, {
        "format": COMPACT_FORMAT_NAME,
        "version": FORMAT_VERSION,
        "config": asdict(net.config),
        "state_dict": _cpu_state(net),
    })
