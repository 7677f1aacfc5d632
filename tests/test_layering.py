"""The algorithm never imports the layers on top of it (docs/ARCHITECTURE.md)."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "bufferx"
LAYERS_ON_TOP = ("tools", "bench", "training", "synth", "datasets")


def _imported_modules(path: Path) -> set[str]:
    """Absolute names of every module ``path`` imports, at any depth (lazy imports included)."""
    package = ["bufferx", *path.relative_to(PACKAGE).parent.parts]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *(node.module.split(".") if node.module else [])])
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
    return found


def test_algorithm_modules_never_import_the_layers_on_top():
    algorithm = [p for p in PACKAGE.rglob("*.py")
                 if p.relative_to(PACKAGE).parts[0] not in LAYERS_ON_TOP
                 and p != PACKAGE / "__init__.py"]  # the package facade lazily re-exports tools (align, localize)
    assert len(algorithm) > 30
    offenders = {}
    for path in algorithm:
        bad = sorted(m for m in _imported_modules(path)
                     if any(m == f"bufferx.{layer}" or m.startswith(f"bufferx.{layer}.") for layer in LAYERS_ON_TOP))
        if bad:
            offenders[str(path.relative_to(PACKAGE))] = bad
    assert offenders == {}


def test_training_never_imports_the_tools():
    """training/ may use the algorithm (and datasets, synth); the command line sits on top of it."""
    training = sorted((PACKAGE / "training").rglob("*.py"))
    assert len(training) >= 5
    offenders = {str(p.relative_to(PACKAGE)): bad for p in training
                 if (bad := sorted(m for m in _imported_modules(p) if m == "bufferx.tools" or m.startswith("bufferx.tools.")))}
    assert offenders == {}


def test_the_check_resolves_relative_and_lazy_imports():
    # nn/encoders.py imports .yaw inside a method and ..patches at module level
    encoders = _imported_modules(PACKAGE / "nn" / "encoders.py")
    assert {"bufferx.nn.yaw", "bufferx.nn.weights"} <= encoders
    assert any(m.startswith("bufferx.patches") for m in encoders)
    assert "bufferx.refinement" in _imported_modules(PACKAGE / "pipeline.py")  # lazy, inside _refine
    # training/ reaches its neighbours with two dots: ..io is bufferx.io, not bufferx.training.io
    assert "bufferx.io.atomic_write" in _imported_modules(PACKAGE / "training" / "distill.py")
