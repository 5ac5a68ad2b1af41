"""Data-parallel training under ``torchrun``: the device, the process group, DDP wrapping.

A trainer calls :func:`setup` once; it returns a :class:`Dist` (rank, world size, torch
device). Without torchrun (no ``WORLD_SIZE`` or ``WORLD_SIZE=1``) it is a single process
and every helper here is a no-op, so a plain run is unchanged. Under
``torchrun --nproc_per_node N`` (which sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``/``MASTER_PORT``) it joins the process group: backend ``gloo`` on CPU,
``nccl`` on CUDA (one GPU per process, ``cuda:LOCAL_RANK``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn

from diffren.runtime.errors import DiffrenError

DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def env_rank_world() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return 0, 1, 0
    return int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", os.environ["RANK"]))


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``cpu`` or ``cuda`` (→ ``cuda:LOCAL_RANK``); a clear error when CUDA is not there."""
    if name not in DEVICES:
        raise DiffrenError(f"--device {name}: choose one of {', '.join(DEVICES)}")
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        why = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
        raise DiffrenError(f"--device cuda: torch.cuda is unavailable ({why}; torch {torch.__version__}); "
                           f"use --device cpu")
    if local_rank >= torch.cuda.device_count():
        raise DiffrenError(f"--device cuda: local rank {local_rank} needs GPU {local_rank}, "
                           f"only {torch.cuda.device_count()} visible (--nproc_per_node ≤ GPUs)")
    torch.cuda.set_device(local_rank)
    return torch.device("cuda", local_rank)


def setup(device: str = "cpu") -> Dist:
    """The device of this process and, under torchrun with ≥ 2 processes, the process group."""
    import torch.distributed as dist

    rank, world, local = env_rank_world()
    dev = resolve_device(device, local)
    if world > 1 and not dist.is_initialized():
        if not dist.is_available():
            raise DiffrenError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
    return Dist(rank, world, local, dev)


def cleanup(d: Dist) -> None:
    import torch.distributed as dist

    if d.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(d: Dist) -> None:
    import torch.distributed as dist

    if d.distributed:
        if d.device.type == "cuda":
            dist.barrier(device_ids=[d.device.index])
        else:
            dist.barrier()


def wrap(module: nn.Module, d: Dist) -> nn.Module:
    """``module`` in DistributedDataParallel (gradients averaged over ranks); as is when single."""
    if not d.distributed:
        return module
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [d.device.index] if d.device.type == "cuda" else None
    return DDP(module, device_ids=ids, output_device=ids[0] if ids else None)


def mean_scalar(x: torch.Tensor | float, d: Dist) -> float:
    """Mean of a scalar over the ranks (its value when single); NaN/Inf on any rank propagate."""
    if not d.distributed:
        return float(x.item() if torch.is_tensor(x) else x)
    import torch.distributed as dist

    t = torch.tensor([float(x.item() if torch.is_tensor(x) else x)], dtype=torch.float64, device=d.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t.item()) / d.world


def gather_objects(obj, d: Dist) -> list:
    """Every rank's ``obj`` (picklable), in rank order, on every rank; ``[obj]`` when single."""
    if not d.distributed:
        return [obj]
    import torch.distributed as dist

    out = [None] * d.world
    dist.all_gather_object(out, obj)
    return out
