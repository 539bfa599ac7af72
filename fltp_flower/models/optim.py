"""AdamW parameter groups with the official HiVT weight-decay rule (also used for HPNet).

Decay only the weights of Linear / Conv / MultiheadAttention / LSTM / GRU modules; biases, LayerNorm / BatchNorm /
Embedding weights and raw `nn.Parameter`s of other modules (tokens, categorical tables) get weight decay 0.
"""

from __future__ import annotations

from torch import nn

DECAY_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.MultiheadAttention, nn.LSTM, nn.GRU)


def decay_names(model: nn.Module) -> tuple[list[str], list[str]]:
    """(names with decay, names without), both sorted; every parameter is in exactly one list."""
    decay: set[str] = set()
    for module_name, module in model.named_modules():
        if not isinstance(module, DECAY_MODULES):
            continue
        for param_name, _ in module.named_parameters():  # recursive, as the official rule
            if "bias" not in param_name and "weight" in param_name:
                decay.add(f"{module_name}.{param_name}" if module_name else param_name)
    names = [name for name, _ in model.named_parameters()]
    return sorted(n for n in names if n in decay), sorted(n for n in names if n not in decay)


def decay_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """[{"params": decayed, "weight_decay": weight_decay}, {"params": the rest, "weight_decay": 0.0}]."""
    params = dict(model.named_parameters())
    decay, no_decay = decay_names(model)
    return [
        {"params": [params[n] for n in decay], "weight_decay": weight_decay},
        {"params": [params[n] for n in no_decay], "weight_decay": 0.0},
    ]
