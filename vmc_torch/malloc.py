"""The entry points' allocator setting: glibc's per-thread cache of freed small chunks (tcache)
made larger, by starting the process again with it in GLIBC_TUNABLES (glibc reads its tunables
only at start-up, so this must run before anything else, torch included).

Why: a compiled step's C++ wrapper makes and frees some 150 small tensor objects a call (a view of
the step's memory pool per buffer); glibc caches 7 freed chunks a size, so most of them went
through malloc's slower bins: `_int_malloc` was 16 % of a one-seed sc run's training time and 9 %
of a 10-seed shard's (perf, this 2-core AMD EPYC). With 4,096 a size (pipeline.train in one
process, alternated): one seed 19.2 / 18.5 s -> 15.2 / 15.1 s, a 10-seed shard 45.1 -> 42.6 s; the same
numbers (the allocator only). Off with VMC_TORCH_MALLOC=default; a GLIBC_TUNABLES that already
sets tcache_count is left as it is.
"""
from __future__ import annotations

import os
import platform
import sys
from typing import Dict, Mapping, Optional

TCACHE_TUNABLE = "glibc.malloc.tcache_count"
TCACHE_COUNT = 4096  # freed chunks a size class the cache keeps (glibc's default: 7; its maximum 65,535)
OPT_OUT = "VMC_TORCH_MALLOC"  # =default: glibc's malloc as it is


def tuned_environment(environ: Mapping[str, str], libc: str) -> Optional[Dict[str, str]]:
    """The environment to start again with (environ plus the tcache tunable), or None where
    nothing is to change: not glibc (libc: platform.libc_ver()'s name), opted out, or the
    tunable set already (which also ends the restart)."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    if libc != "glibc" or environ.get(OPT_OUT) == "default" or TCACHE_TUNABLE in tunables:
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join(filter(None, [tunables, f"{TCACHE_TUNABLE}={TCACHE_COUNT}"]))}


def restart_tuned() -> None:
    """Start this process again, same command line, with `tuned_environment` (Linux with glibc);
    else return.  Only for a program's start (`if __name__ == "__main__":`, before torch)."""
    if not sys.platform.startswith("linux") or not sys.executable:
        return
    env = tuned_environment(os.environ, platform.libc_ver()[0])
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, sys.orig_argv, env)
    except OSError:  # (no exec here, e.g. a sandbox): go on as started, glibc's defaults
        pass
