"""Training on several processes with torch DDP (``torchrun --nproc_per_node N -m diffcap train ...``).

Data parallel with one global batch: ``optim.batch_size`` is the batch of a step over all ranks.
Every rank draws the whole batch with the shared sampling generator (so the draws stay in step
and a run resumes bit-for-bit) and keeps its own ``batch_size / world`` slice of it, the
contiguous block ``rank``: disjoint shares of one draw, as a ``DistributedSampler`` shares out one
shuffled order. Every
loss term is a mean over its batch, so DDP's average of the ranks' gradients is the gradient of
the global batch, as one process computes it, up to the order of the float additions; the
gradient-norm clip then sees the same averaged gradient on every rank.

What differs from one process: the VAEs' reparameterisation noise is drawn from each rank's own
torch RNG stream (seeded by rank; resume restores each rank's state), so stages 1 and 3 match a
single-process run in distribution, not sample for sample; the stage-3 render term renders the
first frame of each rank's slice (``world`` renders per step instead of one).

Rank 0 alone writes the run folder (config, manifest, CSV logs, previews, checkpoints, plots,
metrics.json); the others read the streaming cache rank 0 wrote and ``last.pt`` on resume. The
backend is ``gloo`` on CPU and ``nccl`` on CUDA (one GPU per local rank).
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..core.errors import ConfigError


@dataclass(frozen=True)
class Ranks:
    """Where this process stands: ``rank`` of ``world`` processes (0 of 1 without torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """True on the process that writes the run folder."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def setup(device: torch.device) -> tuple[Ranks, torch.device]:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1 in the environment), or
    stay single-process. Returns (Ranks, the device this rank trains on)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks(), device
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if rank > 0:
        os.environ["DIFFCAP_NO_PROGRESS"] = "1"  # one progress bar: rank 0's
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Ranks(rank, world, local), device


def local_batch(batch: int, r: Ranks, name: str = "optim.batch_size") -> slice:
    """The slice of a global batch this rank computes (``batch``, the config field ``name``, must
    divide evenly)."""
    if batch % r.world:
        raise ConfigError(f"{name} = {batch} does not split over {r.world} processes; "
                          f"use a multiple of {r.world} (it is the global batch of a step)")
    n = batch // r.world
    return slice(r.rank * n, (r.rank + 1) * n)


def shard(r: Ranks, *xs: torch.Tensor):
    """Each tensor's rows of this rank (first dimension = the global batch); one tensor -> itself."""
    if not r.active:
        return xs[0] if len(xs) == 1 else xs
    out = tuple(x[local_batch(len(x), r)] for x in xs)
    return out[0] if len(out) == 1 else out


def mean_over_ranks(x: torch.Tensor, r: Ranks) -> torch.Tensor:
    """The average of a (detached) tensor over the ranks: the global batch's loss for logging
    and the divergence check (a NaN on any rank stops every rank at the same step)."""
    if not r.active:
        return x
    y = x.detach().clone()
    dist.all_reduce(y)
    return y / r.world


def barrier(r: Ranks) -> None:
    if r.active:
        dist.barrier()


@contextlib.contextmanager
def main_first(r: Ranks):
    """Rank 0 runs the block first (e.g. writes the streaming cache); the others after it."""
    if not r.is_main:
        barrier(r)
    yield
    if r.is_main:
        barrier(r)


class NullLog:
    """What the ranks other than 0 log to (nothing); the signature of ``train._CsvLog``."""

    def __init__(self, *args, **kw):
        pass

    def write(self, row: dict) -> None:
        pass

    def close(self) -> None:
        pass


class _Step(torch.nn.Module):
    """The model plus one stage's loss function, as the module DDP wraps (its forward is a step)."""

    def __init__(self, model: torch.nn.Module, fn):
        super().__init__()
        self.model = model
        self.fn = fn

    def forward(self, batch: int):
        return self.fn(batch)


def stage_step(model: torch.nn.Module, fn, r: Ranks, device: torch.device):
    """``fn`` (batch -> loss terms) made DDP-aware for the parameters trainable now: call it on
    every rank in step; its backward averages the gradients over the ranks. Build it again when
    the trainable set changes (a new stage). Single-process: ``fn`` itself."""
    if not r.active:
        return fn
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [device.index] if device.type == "cuda" else None
    # a stage leaves some trainable parameters without gradient (e.g. the pose MLP in stage 1)
    return DDP(_Step(model, fn), device_ids=ids, find_unused_parameters=True)


def rng_state(device: torch.device) -> list:
    """This process's torch RNG states: [CPU, the CUDA device's or None] (the VAE noise and the
    crops' dropout masks are drawn on the training device)."""
    return [torch.get_rng_state(), torch.cuda.get_rng_state(device) if device.type == "cuda" else None]


def set_rng_state(state, device: torch.device) -> None:
    """Restore :func:`rng_state` (a bare CPU state: a checkpoint written before the CUDA one was kept)."""
    cpu, dev = (state, None) if isinstance(state, torch.Tensor) else state
    torch.set_rng_state(cpu)
    if dev is not None and device.type == "cuda":
        torch.cuda.set_rng_state(dev, device)


def rng_states(r: Ranks, device: torch.device) -> list | None:
    """Every rank's :func:`rng_state` (on rank 0; None elsewhere), for the checkpoint."""
    state = rng_state(device)
    if not r.active:
        return [state]
    got = [None] * r.world if r.is_main else None
    dist.gather_object(state, got, dst=0)
    return got


def seed_rank(seed: int, r: Ranks, device: torch.device, states: list | None = None) -> None:
    """Give each rank its own noise stream: restore its saved state (resume) or seed it by rank.
    Rank 0 keeps the single-process stream."""
    if states is not None and len(states) == r.world:
        set_rng_state(states[r.rank], device)
    elif r.rank > 0:
        torch.manual_seed(seed + 7919 * r.rank)
