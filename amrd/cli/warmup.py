"""``amrd warmup``: compile every numba kernel into the cache, one progress line per kernel group.

Run it once at install (the systemd unit runs it as ``ExecStartPre``, with the unit's
``NUMBA_CACHE_DIR``): the daemon then starts in seconds instead of compiling for minutes. With a
warm cache it only loads the kernels and says so. Exit 0, or 1 when a warm-up failed (the error
names the group).
"""

from __future__ import annotations

import argparse
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..warmup import GROUPS_BY_NAME

    parser.add_argument("groups", nargs="*", metavar="GROUP",
                        help=f"only these kernel groups (default all: {', '.join(repr(n) for n in GROUPS_BY_NAME)})")


def run(args: argparse.Namespace) -> int:
    from ..warmup import GROUPS, describe, groups, warm_up

    try:
        selected = groups(*args.groups) if args.groups else GROUPS
    except ValueError as exc:
        print(f"amrd warmup: {exc}", file=sys.stderr)
        return 2
    import numba.core.config as numba_config

    cache = getattr(numba_config, "CACHE_DIR", "") or "__pycache__ beside each module"
    print(f"amrd warmup: {len(selected)} kernel groups into the numba cache ({cache})", flush=True)

    def line(i, n, g, r):
        if r is None:
            print(f"[{i}/{n}] {g.name} ...", flush=True)
        else:
            print(f"[{i}/{n}] {describe(r)}", flush=True)

    t0 = time.perf_counter()
    try:
        results = warm_up(selected, line)
    except BrokenPipeError:
        raise  # `amrd warmup | head`: amrd's main ends quietly
    except Exception as exc:  # a kernel that does not compile is a bug: name where
        print(f"amrd warmup: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    compiled = sum(r.compiled for r in results)
    print(f"amrd warmup: done in {time.perf_counter() - t0:.1f} s; {compiled} kernel signatures compiled, "
          f"{sum(r.from_cache for r in results)} loaded from the cache", flush=True)
    return 0
