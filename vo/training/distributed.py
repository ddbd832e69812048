"""Process-group setup for ``torchrun`` and the per-rank data order.

``vo-train`` runs unchanged as one process or under
``torchrun --nproc_per_node=N``: :func:`setup` reads the ``RANK`` /
``WORLD_SIZE`` / ``LOCAL_RANK`` variables torchrun sets, picks NCCL when the
run uses CUDA and gloo otherwise, and pins each rank to its GPU.

The data order is a pure function of ``(seed, step)``: :func:`batch_indices`
gives the sample indices a rank reads at a step. An epoch is one seeded
permutation of the dataset; every step takes the next ``batch * world``
indices of it and rank r keeps every world-th of them, starting at r (the
interleaving of torch's ``DistributedSampler``). Because nothing depends on
iterator state, a resumed run reads exactly the batches the uninterrupted
run would have read.
"""

from __future__ import annotations

import datetime
import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the job."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Rank 0: the only writer of checkpoints, logs and progress."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(pref: str, local_rank: int = 0) -> torch.device:
    """``auto`` → this rank's GPU if CUDA is available, else the CPU."""
    if pref not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {pref!r}")
    if pref == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        if pref == "cuda":
            raise ValueError("--device cuda: CUDA is not available on this machine")
        return torch.device("cpu")
    return torch.device("cuda", local_rank % torch.cuda.device_count())


def setup(device_pref: str = "auto", timeout_s: float = 600.0) -> DistInfo:
    """Initialise the process group when launched by torchrun; a no-op otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_pref, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(
            backend=backend, timeout=datetime.timedelta(seconds=timeout_s)
        )
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=device)


def cleanup() -> None:
    """Tear down the process group if :func:`setup` made one."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        dist.barrier()


def all_true(flag: bool, info: DistInfo) -> bool:
    """True only if ``flag`` is true on every rank (so all ranks take the same branch)."""
    if not info.distributed:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0.5)


def mean_over_ranks(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Average a small tensor over ranks (for logging)."""
    if not info.distributed:
        return values
    v = values.detach().clone().to(info.device)
    dist.all_reduce(v, op=dist.ReduceOp.SUM)
    return v / info.world_size


def broadcast_object(obj, info: DistInfo):
    """Rank 0's ``obj`` on every rank."""
    if not info.distributed:
        return obj
    holder = [obj]
    dist.broadcast_object_list(holder, src=0)
    return holder[0]


def steps_per_epoch(n_samples: int, batch: int, world_size: int) -> int:
    """Full global batches per epoch (the remainder of each permutation is dropped)."""
    per_step = batch * world_size
    if n_samples < per_step:
        raise ValueError(
            f"the dataset has {n_samples} triplets, fewer than one global batch "
            f"(batch {batch} x {world_size} processes = {per_step})"
        )
    return n_samples // per_step


def epoch_permutation(n_samples: int, seed: int, epoch: int) -> torch.Tensor:
    """The seeded order of epoch ``epoch`` (independent of any global RNG)."""
    g = torch.Generator()
    g.manual_seed(_mix(seed, epoch))
    return torch.randperm(n_samples, generator=g)


def batch_indices(
    step: int, n_samples: int, batch: int, seed: int, rank: int = 0, world_size: int = 1
) -> list[int]:
    """Sample indices read by ``rank`` at 0-based ``step``.

    Returns ``batch`` indices into the dataset.
    """
    spe = steps_per_epoch(n_samples, batch, world_size)
    epoch, within = divmod(step, spe)
    perm = epoch_permutation(n_samples, seed, epoch)
    per_step = batch * world_size
    global_batch = perm[within * per_step:(within + 1) * per_step]
    return global_batch[rank::world_size].tolist()


def sample_seed(seed: int, step: int, slot: int) -> int:
    """Seed for the augmentation of the sample in global slot ``slot`` of ``step``.

    The same for any number of workers or processes and across a resume.
    """
    return _mix(seed, step, slot)


def _mix(*parts: int) -> int:
    digest = hashlib.blake2b(
        ",".join(str(int(p)) for p in parts).encode(), digest_size=8
    ).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)
