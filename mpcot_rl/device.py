"""Where things run: the one device resolver of the package.

Example:
    >>> from mpcot_rl.device import resolve_device
    >>> resolve_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["DeviceBridge", "on_device", "resolve_device"]


def resolve_device(name: str | torch.device) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else is passed to ``torch.device``.

    Raises:
        ValueError: for a name ``torch.device`` does not accept, or ``cuda`` without a GPU.
    """
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"unknown device {name!r}: use auto, cpu, cuda or cuda:N") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but no CUDA device is available here")
    return device


class DeviceBridge(TensorDictModuleBase):
    """Runs ``module`` on ``device`` for inputs that live elsewhere (see :func:`on_device`).

    Args:
        module: a ``TensorDictModuleBase`` whose parameters are on ``device``.
        device: where it runs.
    """

    def __init__(self, module: TensorDictModuleBase, device: torch.device) -> None:
        super().__init__()
        self.module, self.device = module, device
        self.in_keys = list(getattr(module, "in_keys", []))
        self.out_keys = list(getattr(module, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        home = tensordict.device or torch.device("cpu")
        out = self.module(tensordict.to(self.device))
        for key in self.out_keys:
            value = out.get(key, None)
            if value is not None:
                tensordict.set(key, value.to(home))
        return tensordict


def on_device(module: TensorDictModuleBase, device: str | torch.device) -> TensorDictModuleBase:
    """``module`` run on ``device`` from inputs that live elsewhere (an env's CPU TensorDicts).

    Each call moves the input TensorDict to ``device``, runs ``module`` there and writes its
    ``out_keys`` back on the input's device, so that the env and a chunk cache (TorchRL's
    ``MultiStepActorWrapper`` around the result) stay where they are. For ``"cpu"`` the module
    is returned as it is.

    Args:
        module: a ``TensorDictModuleBase`` whose parameters are on ``device``.
        device: where it runs (``resolve_device`` names: ``cpu``, ``cuda``, ``cuda:N``, ``auto``).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> m = TensorDictModule(torch.nn.Linear(2, 1), in_keys=["x"], out_keys=["y"])
        >>> on_device(m, "cpu") is m
        True
    """
    device = resolve_device(device)
    if device.type == "cpu":
        return module
    if not isinstance(module, TensorDictModuleBase):
        raise TypeError(f"module must be a TensorDictModuleBase, got {type(module)}")
    return DeviceBridge(module, device)
