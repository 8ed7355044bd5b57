"""Parameter table per top-level submodule."""

from __future__ import annotations

from torch import nn


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def parameter_summary(model: nn.Module) -> str:
    """Text table: parameters of every top-level submodule (and direct parameters), total."""
    rows: list[tuple[str, int, int]] = []
    for name, child in model.named_children():
        rows.append((name, count_parameters(child), count_parameters(child, trainable_only=True)))
    direct = [p for n, p in model.named_parameters(recurse=False)]
    if direct:
        rows.append(("(own parameters)", sum(p.numel() for p in direct),
                     sum(p.numel() for p in direct if p.requires_grad)))
    total = count_parameters(model)
    trainable = count_parameters(model, trainable_only=True)
    width = max([len("module"), len("total")] + [len(r[0]) for r in rows])
    lines = [f"{'module':<{width}}  {'params':>10}  {'trainable':>10}  {'share':>6}",
             "-" * (width + 32)]
    for name, n, t in rows:
        share = 100.0 * n / total if total else 0.0
        lines.append(f"{name:<{width}}  {n:>10,}  {t:>10,}  {share:>5.1f}%")
    lines.append("-" * (width + 32))
    lines.append(f"{'total':<{width}}  {total:>10,}  {trainable:>10,}  100.0%")
    return "\n".join(lines)
