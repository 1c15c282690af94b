"""How many episodes fit in memory: one episode's state, the memory the states may take, the effective limit.

Every episode holds a ``PolicyState`` for its whole life: the world memory (``world_capacity`` x ``d_model``
features, allocated at full capacity from the first step), the ego bank, the tokenised instruction and the camera
constants. Its bytes are measured once, after the policy is loaded, as the sum of ``nbytes`` of every tensor of
``policy.new_state([spec])`` (a stepped state has the same tensors: the memories never grow). While a batch runs,
its episodes' states exist twice more (the stacked input and the new states), so ``n`` episodes need
``n + 2 * min(n, max_batch)`` states' bytes.

The budget is ``--memory-budget-bytes`` when given, else what is available when the model is loaded minus a
reserve for the steps' activations and the rest of the process (``RESERVE_FRACTION``, at least ``RESERVE_MIN``):
on a CPU the kernel's ``MemAvailable`` (``/proc/meminfo``), or a cgroup memory limit's headroom when that is
lower (a container's limit is not in ``/proc/meminfo``); on CUDA the device's free memory plus what torch's
allocator holds unused. The server holds at most ``min(--max-episodes, what fits)`` episodes.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from atlasvla.model.policy import AtlasPolicy, EpisodeSpec, PolicyState

from .snapshots import flatten_tensors

__all__ = [
    "CapacityError",
    "EpisodeCapacity",
    "RESERVE_FRACTION",
    "RESERVE_MIN",
    "available_memory",
    "episodes_that_fit",
    "measure_capacity",
    "state_bytes",
]

log = logging.getLogger("atlasvla.server.capacity")

#: Share of the available memory left to the steps' activations, the runtimes and the rest of the process.
RESERVE_FRACTION = 0.10
#: The reserve is at least this, bytes.
RESERVE_MIN = 1 << 30
#: States of a batch's episodes held beside theirs while it runs: the stacked input and the new states.
BATCH_COPIES = 2

_CGROUP_V2 = Path("/sys/fs/cgroup")
_CGROUP_V1 = Path("/sys/fs/cgroup/memory")


class CapacityError(RuntimeError):
    """The memory the episodes may take cannot be measured, or not one episode fits in it."""


def _size(n: float) -> str:
    """Bytes for people: 35.2 MB, 18.3 GB (powers of 1000)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


@dataclass(frozen=True)
class EpisodeCapacity:
    """The measured figures and the episode limit that follows from them."""

    state_bytes: int  # one episode's PolicyState, all tensors
    world_bytes: int  # of which the world memory
    ego_bytes: int  # of which the ego bank
    budget_bytes: int  # what the episodes' states may take in all
    budget_source: str  # where the budget comes from, for logs and messages
    max_batch: int
    max_episodes: int  # --max-episodes

    @property
    def fits(self) -> int:
        """Episodes whose states (with a batch's working copies) fit in the budget."""
        return episodes_that_fit(self.budget_bytes, self.state_bytes, self.max_batch)

    @property
    def limit(self) -> int:
        """Episodes the server holds at most: ``min(--max-episodes, fits)``."""
        return min(self.max_episodes, self.fits)

    @property
    def memory_bound(self) -> bool:
        """True when memory, not --max-episodes, sets the limit."""
        return self.fits < self.max_episodes

    def figures(self) -> str:
        """'34.7 MB per episode state (world memory 33.6 MB, ego bank 1.0 MB) in a memory budget of 4.1 GB (...)'."""
        return (
            f"{_size(self.state_bytes)} per episode state (world memory {_size(self.world_bytes)}, ego bank "
            f"{_size(self.ego_bytes)}) in a memory budget of {_size(self.budget_bytes)} ({self.budget_source})"
        )

    def why_limited(self) -> str:
        """Why the limit is what it is, for the RESOURCE_EXHAUSTED message ('' when --max-episodes sets it)."""
        if not self.memory_bound:
            return ""
        return f"all that fit in memory: {self.figures()}, --max-episodes {self.max_episodes}"

    def describe(self) -> str:
        """The start-up log line."""
        source = f"memory: {self.fits} fit" if self.memory_bound else f"--max-episodes; {self.fits} would fit"
        return f"episode limit {self.limit} ({source}); {self.figures()}"


def state_bytes(state: PolicyState) -> tuple[int, int, int]:
    """(all, world memory, ego bank) bytes of ``state``'s tensors."""
    tensors = flatten_tensors(state)
    total = sum(int(t.nbytes) for t in tensors.values())
    world = sum(int(t.nbytes) for name, t in tensors.items() if name.startswith("memory.world."))
    ego = sum(int(t.nbytes) for name, t in tensors.items() if name.startswith("memory.ego."))
    return total, world, ego


def episodes_that_fit(budget_bytes: int, per_episode: int, max_batch: int) -> int:
    """The most ``n`` with ``(n + BATCH_COPIES * min(n, max_batch)) * per_episode <= budget_bytes``."""
    if per_episode <= 0:
        raise ValueError(f"an episode state of {per_episode} bytes")
    slots = max(0, int(budget_bytes)) // int(per_episode)
    full = (1 + BATCH_COPIES) * max_batch  # slots of max_batch episodes with their working copies
    return slots - BATCH_COPIES * max_batch if slots >= full else slots // (1 + BATCH_COPIES)


def _read_int(path: Path) -> Optional[int]:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # "max" (no limit) -> None


def _inactive_file(stat: Path, key: str) -> int:
    """Page cache the kernel reclaims first (counted in a cgroup's usage, not in its working set)."""
    try:
        found = re.search(rf"^{key} (\d+)$", stat.read_text(), re.MULTILINE)
    except OSError:
        return 0
    return int(found.group(1)) if found else 0


def _cgroup_headroom() -> Optional[int]:
    """A cgroup memory limit minus the working set (usage less inactive page cache); None without a limit."""
    for limit_file, usage_file, stat_key in (
        (_CGROUP_V2 / "memory.max", _CGROUP_V2 / "memory.current", "inactive_file"),
        (_CGROUP_V1 / "memory.limit_in_bytes", _CGROUP_V1 / "memory.usage_in_bytes", "total_inactive_file"),
    ):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is None or usage is None or limit >= 1 << 60:  # v1 writes "no limit" as a huge number
            continue
        used = usage - _inactive_file(limit_file.parent / "memory.stat", stat_key)
        return max(0, limit - max(0, used))
    return None


def _mem_available() -> Optional[int]:
    try:
        found = re.search(r"^MemAvailable:\s+(\d+) kB$", Path("/proc/meminfo").read_text(), re.MULTILINE)
    except OSError:
        return None
    return int(found.group(1)) * 1024 if found else None


def available_memory(device: torch.device) -> tuple[int, str]:
    """(bytes available to new episode states on ``device``, where the figure comes from)."""
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        idle = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(free + idle), f"{device}: free memory {_size(free)} + {_size(idle)} held unused by torch"
    meminfo, cgroup = _mem_available(), _cgroup_headroom()
    if cgroup is not None and (meminfo is None or cgroup < meminfo):
        return cgroup, f"headroom of the cgroup memory limit {_size(cgroup)}"
    if meminfo is None:
        raise CapacityError("cannot read MemAvailable from /proc/meminfo; set --memory-budget-bytes")
    return meminfo, f"MemAvailable {_size(meminfo)}"


def _probe_spec(policy: AtlasPolicy) -> EpisodeSpec:
    s = int(policy.config.image_size)
    f = s / 2 / np.tan(np.radians(30))
    return EpisodeSpec("measure", f, f, s / 2, s / 2, s, s, np.eye(4, dtype=np.float32))


def measure_capacity(policy: AtlasPolicy, budget_bytes: int, max_episodes: int, max_batch: int) -> EpisodeCapacity:
    """One episode's state bytes and the budget (``budget_bytes``, or measured when 0); see the module docstring."""
    total, world, ego = state_bytes(policy.new_state([_probe_spec(policy)]))
    if budget_bytes > 0:
        budget, source = int(budget_bytes), "--memory-budget-bytes"
    else:
        available, where = available_memory(policy.device)
        reserve = max(RESERVE_MIN, int(RESERVE_FRACTION * available))
        budget, source = max(0, available - reserve), f"{where} minus a reserve of {_size(reserve)}"
    return EpisodeCapacity(total, world, ego, budget, source, max(1, int(max_batch)), int(max_episodes))
