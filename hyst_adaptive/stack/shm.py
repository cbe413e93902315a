"""Fast DDS shared-memory files left in /dev/shm by nodes killed with a signal.

A node that exits cleanly removes its segments; one killed by SIGKILL cannot, and its files (its
own segment, the port segments it kept open, their lock and mutex files) stay in /dev/shm until
someone removes them. The launcher notes which files each of its nodes uses while they run and,
once every node is gone, removes those of killed nodes that no live process uses any more.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ShmFiles"]


class ShmFiles:
    """Fast DDS shared-memory files (/dev/shm) that the launched nodes use, so that those of a
    node killed by a signal (which cannot clean up) are removed afterwards.

    Only files that one of our PIDs had mapped or open (read from /proc/<pid>/maps and fd while
    it ran) are candidates, and only those that no live process uses any more are removed, with
    their lock (``_el``) and mutex (``sem.*_mutex``) companions: nothing of anyone else's."""

    ROOT = Path("/dev/shm")

    def __init__(self):
        self.used: dict[str, set[str]] = {}

    def note(self, procs: dict) -> None:
        for role, p in procs.items():
            if p.poll() is None:
                self.used.setdefault(role, set()).update(_shm_names(p.pid))

    def remove_orphans(self, procs: dict, codes: dict) -> list[str]:
        killed = [r for r, c in codes.items() if c is not None and c < 0]
        names: set[str] = set()
        for role in killed:
            for name in self.used.get(role, ()):
                base = name[:-3] if name.endswith("_el") else name
                if base.startswith("fastrtps_"):
                    names.update((base, base + "_el", f"sem.{base}_mutex"))
        names = {n for n in names if (self.ROOT / n).exists()}
        if not names:
            return []
        busy = _shm_in_use(exclude=os.getpid())
        mine = _shm_names(os.getpid())
        # Fast DDS keeps the segments it has read from mapped for the life of this process,
        # after its participant is gone; a killed node's own segment (random name, written only
        # by that node) is never opened again, so our stale mapping does not keep it. Port
        # segments are opened by number, and one we still map stays.
        busy |= {n for n in mine if not _participant_segment(n)}
        removed = []
        for n in sorted(names - busy):
            try:
                (self.ROOT / n).unlink()
                removed.append(n)
            except OSError:
                pass
        return removed


def _shm_names(pid: int) -> set[str]:
    """Names of the /dev/shm files process ``pid`` has mapped or open ({} if it is gone)."""
    out = set()
    try:
        with open(f"/proc/{pid}/maps") as fh:
            for line in fh:
                i = line.find("/dev/shm/")
                if i >= 0:
                    out.add(line[i + 9:].strip().removesuffix(" (deleted)"))
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("/dev/shm/"):
                out.add(target[9:])
    except OSError:
        pass
    return out


def _shm_in_use(exclude: int | None = None) -> set[str]:
    """Every /dev/shm file some live process on this machine (but ``exclude``) has mapped or
    open."""
    busy = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != exclude:
            busy |= _shm_names(int(entry))
    return busy


def _participant_segment(name: str) -> bool:
    """fastrtps_<16 hex digits>[_el] (a participant's own segment), not fastrtps_port<N>."""
    base = name.removeprefix("sem.").removesuffix("_mutex").removesuffix("_el")
    tail = base.removeprefix("fastrtps_")
    return tail != base and len(tail) == 16 and all(c in "0123456789abcdef" for c in tail)
